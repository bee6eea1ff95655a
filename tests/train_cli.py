"""Running ``train.py`` as a user does, for the end-to-end tests (one torch thread).

A fresh ``python train.py`` spends 7-8 s importing torch, TorchRL, Hydra and the plugin before
it trains a smoke run in 5; the suite starts ~90 of them. So :func:`run_train` and
:func:`start_train` fork each run from a server that imported all of that once
(:mod:`multiprocessing`'s ``forkserver``, preloading :func:`preloaded_modules`): the child sets its
argv, environment, working directory and standard streams, then runs ``train.py`` as
``__main__`` (:func:`runpy.run_path`, what ``python train.py`` does). It is a process of its own
with a real pid: SIGKILL, SIGINT and SIGTERM reach it as they reach a ``python train.py``, and
its exit code is the script's. The server never runs torch, so the fork copies no thread pool.
:func:`run_train_fresh` keeps the plain ``subprocess`` route for the few tests that check what
only a fresh interpreter shows (import-time warnings, ``python train.py`` itself).
"""

from __future__ import annotations

import multiprocessing
import os
import runpy
import shutil
import subprocess
import sys
import tempfile
import threading
import weakref

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TRAIN = os.path.join(ROOT, "train.py")
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "HYDRA_FULL_ERROR": "0"}

_context = None
_context_lock = threading.Lock()


#: third-party modules a run imports on first use (TorchRL's own Hydra config groups,
#: ``torchrl.trainers.algorithms.configs``, stay out: importing them changes what composes, and
#: a run must meet them only where a fresh ``python train.py`` would)
THIRD_PARTY = (
    "torch",
    "tensordict",
    "torchrl",
    "torchrl.checkpoint",
    "torchrl.collectors",
    "torchrl.envs",
    "torchrl.envs.libs.pettingzoo",
    "torchrl.envs.libs.vmas",
    "torchrl.trainers",
    "hydra",
    "omegaconf",
    "pettingzoo",
    "vmas",
)


def preloaded_modules() -> list[str]:
    """What the server imports: the third-party modules, then every module of the plugin and
    of ``envs`` (found on disk, not imported here)."""
    names = list(THIRD_PARTY)
    for package in ("torchrl_sparse_attn", "envs"):
        base = os.path.join(ROOT, package)
        for folder, _, files in sorted(os.walk(base)):
            rel = os.path.relpath(folder, ROOT).replace(os.sep, ".")
            if "__init__.py" not in files:
                continue
            names.append(rel)
            names += [
                f"{rel}.{f[:-3]}" for f in sorted(files) if f.endswith(".py") and f != "__init__.py"
            ]
    return names


def _forkserver():
    """The ``forkserver`` context, its server started once (under :data:`ENV`) with
    :func:`preloaded_modules` imported; a module that fails to import (an optional extra not
    installed) is left to the run, which imports it (and fails) itself."""
    global _context
    with _context_lock:
        if _context is None:
            ctx = multiprocessing.get_context("forkserver")
            ctx.set_forkserver_preload(preloaded_modules())
            saved = dict(os.environ)
            os.environ.update(ENV)
            try:
                from multiprocessing import forkserver

                forkserver.ensure_running()
            finally:
                os.environ.clear()
                os.environ.update(saved)
            _context = ctx
        return _context


def _child(args: list[str], cwd: str, env: dict, out_path: str, err_path: str) -> None:
    """In the forked process: ``python train.py *args`` in ``cwd`` with ``env``."""
    os.environ.clear()
    os.environ.update(env)
    os.chdir(cwd)
    for fd, path in ((1, out_path), (2, err_path)):
        target = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
        os.dup2(target, fd)
        os.close(target)
    # as in a process whose streams are pipes: stdout block-buffered, stderr line-buffered
    sys.stdout = open(1, "w", buffering=-1, closefd=False)  # noqa: SIM115
    sys.stderr = open(2, "w", buffering=1, closefd=False)  # noqa: SIM115
    sys.argv = [TRAIN, *args]
    try:
        runpy.run_path(TRAIN, run_name="__main__")
    finally:
        sys.stdout.flush()
        sys.stderr.flush()


class TrainProcess:
    """A forked ``python train.py``: the part of :class:`subprocess.Popen` the tests use."""

    def __init__(self, args, cwd=None, env=None):
        self.args = [sys.executable, TRAIN, *args]
        self._dir = tempfile.mkdtemp(prefix="train-cli-")
        # a process killed and only waited for (never communicated with) leaves no folder
        weakref.finalize(self, shutil.rmtree, self._dir, True)
        self._out = os.path.join(self._dir, "stdout")
        self._err = os.path.join(self._dir, "stderr")
        self._process = _forkserver().Process(
            target=_child,
            args=(list(args), os.fspath(cwd or ROOT), dict(env or ENV), self._out, self._err),
        )
        self._process.start()
        self.pid = self._process.pid
        self.returncode = None

    def poll(self):
        code = self._process.exitcode
        if code is not None:
            self.returncode = code
        return code

    def wait(self, timeout=None):
        self._process.join(timeout)
        if self.poll() is None:
            raise subprocess.TimeoutExpired(self.args, timeout)
        return self.returncode

    def send_signal(self, signum):
        os.kill(self.pid, signum)

    def kill(self):
        self._process.kill()

    def communicate(self, timeout=None):
        """Waits for the end; returns its ``(stdout, stderr)`` as text."""
        try:
            self.wait(timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            self.wait()
            raise
        with open(self._out) as out, open(self._err) as err:
            return out.read(), err.read()


def start_train(args, cwd=None, env=None) -> TrainProcess:
    """``python train.py *args`` started in ``cwd`` (the repository by default), not waited for."""
    return TrainProcess(args, cwd=cwd, env=env)


def run_train(args, cwd=None, timeout=300, env=None) -> subprocess.CompletedProcess:
    """``python train.py *args`` in ``cwd`` (the repository by default), output captured."""
    process = start_train(args, cwd=cwd, env=env)
    stdout, stderr = process.communicate(timeout)
    return subprocess.CompletedProcess(process.args, process.returncode, stdout, stderr)


def run_train_fresh(args, cwd=None, timeout=300) -> subprocess.CompletedProcess:
    """``python train.py *args`` in a fresh interpreter (:mod:`subprocess`), output captured."""
    return subprocess.run(
        [sys.executable, TRAIN, *args],
        cwd=cwd or ROOT,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
