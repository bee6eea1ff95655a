"""One process trains a run directory at a time: a kernel lock on ``<run>/run.lock``.

Two processes on one run (two launchers, two ``resume=`` commands, a launcher and a resume typed
by hand) would both train it and interleave their rows in one ``metrics.csv``. :class:`RunLock`
takes an exclusive ``fcntl.flock`` on the run's lock file, which the kernel releases when the
process dies (SIGKILL included: no stale lock to clean), and writes ``pid@host`` into it, since
``flock`` can be node-local on network file systems and the refusal should say who holds it.

Example:
    >>> import tempfile
    >>> d = tempfile.mkdtemp()
    >>> with RunLock(d) as lock:
    ...     lock.holder == RunLock.me()
    True
"""

from __future__ import annotations

import fcntl
import os
import socket

__all__ = ["LOCK_FILE", "RunLock", "RunLockedError"]

LOCK_FILE = "run.lock"


class RunLockedError(RuntimeError):
    """The run directory is being trained by another process."""


class RunLock:
    """An exclusive lock on a run directory, held while the process trains it.

    Args:
        run_dir (str): the run directory (created if missing).

    Raises:
        RunLockedError: on entering, when another process holds the lock; the message names
            it (``pid@host``) and the lock file.
    """

    def __init__(self, run_dir: str) -> None:
        self.run_dir = run_dir
        self.path = os.path.join(run_dir, LOCK_FILE)
        self._fd: int | None = None
        self.holder: str | None = None

    @staticmethod
    def me() -> str:
        return f"{os.getpid()}@{socket.gethostname()}"

    def acquire(self) -> RunLock:
        os.makedirs(self.run_dir, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = os.pread(fd, 256, 0).decode(errors="replace").strip() or "another process"
            os.close(fd)
            raise RunLockedError(
                f"run {self.run_dir} is being trained by {holder} (lock {self.path}): wait for "
                "it to end or stop it; nothing of the run was touched"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, self.me().encode(), 0)
        os.fsync(fd)
        self._fd = fd
        self.holder = self.me()
        return self

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> RunLock:
        return self if self._fd is not None else self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
