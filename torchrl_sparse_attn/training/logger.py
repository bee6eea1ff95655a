"""A run's log: ``metrics.csv`` plus any TorchRL loggers, and the registry of logger names.

:class:`RunLogger` writes one row per call to ``<out_dir>/metrics.csv`` (flushed and fsynced, a
column that first appears later widens the header of the whole file) and sends every finite
scalar of the row to each TorchRL logger. :func:`make_loggers` builds TorchRL loggers from
config names through the :data:`LOGGERS` registry; :func:`register_logger` adds one.

Example:
    >>> import os, tempfile
    >>> run = RunLogger(tempfile.mkdtemp())
    >>> run.log({"episodes": 12, "train_return": -3.5}, step=300)
    >>> run.log({"episodes": 24, "train_return": -2.0, "eval_return": 1.25}, step=600)
    >>> print(open(os.path.join(run.out_dir, "metrics.csv")).read().strip())
    episodes,train_return,eval_return
    12,-3.5,
    24,-2,1.25
"""

from __future__ import annotations

import csv
import importlib.util
import io
import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from .checkpoint import atomic_write_bytes

__all__ = [
    "LOGGERS",
    "LoggerSpec",
    "ProgressReporter",
    "RunLogger",
    "logger_names",
    "make_loggers",
    "register_logger",
]


@dataclass(frozen=True)
class LoggerSpec:
    """A logger name of the config: how to build it and the packages it needs.

    Attributes:
        name (str): the name in ``loggers=[...]``.
        build (Callable[[str], Any]): ``log_dir -> logger`` with TorchRL's ``Logger`` interface
            (``log_scalar(name, value, step=...)``).
        requires (tuple[str, ...]): modules that must be importable.
    """

    name: str
    build: Callable[[str], Any]
    requires: tuple[str, ...] = ()


def _torchrl_logger(kind: str) -> Callable[[str], Any]:
    def build(log_dir: str):
        from torchrl.record.loggers import get_logger

        return get_logger(kind, logger_name=log_dir, experiment_name=kind)

    return build


#: name -> :class:`LoggerSpec`; read by :func:`make_loggers` and the config validation.
LOGGERS: dict[str, LoggerSpec] = {}


def register_logger(
    name: str, build: Callable[[str], Any], *, requires: Sequence[str] = (), overwrite: bool = False
) -> LoggerSpec:
    """Makes ``name`` usable in ``loggers=[...]``.

    Args:
        name (str): the config name.
        build (Callable[[str], Any]): ``log_dir -> logger`` (``log_dir`` is ``<run>/logs``).

    Keyword Args:
        requires (sequence of str): modules the logger needs; a missing one is reported when
            the logger is asked for, not at registration.
        overwrite (bool): replace an existing entry. Defaults to ``False``.

    Examples:
        >>> class Printer:
        ...     def log_scalar(self, name, value, step=None):
        ...         print(name, value, step)
        >>> _ = register_logger("printer", lambda log_dir: Printer())
        >>> make_loggers(["printer"], "/tmp")[0].log_scalar("return", 1.5, step=10)
        return 1.5 10
        >>> del LOGGERS["printer"]
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"logger name must be a non-empty string, got {name!r}")
    if name in LOGGERS and not overwrite:
        raise ValueError(f"logger {name!r} is registered already (pass overwrite=True)")
    spec = LoggerSpec(name, build, tuple(requires))
    LOGGERS[name] = spec
    return spec


register_logger("csv", _torchrl_logger("csv"))
register_logger("tensorboard", _torchrl_logger("tensorboard"), requires=("tensorboard",))
register_logger("wandb", _torchrl_logger("wandb"), requires=("wandb",))


def logger_names() -> tuple[str, ...]:
    """The registered logger names, in registration order."""
    return tuple(LOGGERS)


def make_loggers(names: Sequence[str], out_dir: str) -> list:
    """Builds the named loggers, writing under ``<out_dir>/logs``.

    Raises:
        ValueError: an unknown name (listing the registered ones), or a logger whose package
            is not installed.
    """
    unknown = [n for n in names if n not in LOGGERS]
    if unknown:
        raise ValueError(f"unknown logger(s) {unknown}: expected any of {list(LOGGERS)}")
    loggers = []
    for name in names:
        spec = LOGGERS[name]
        missing = [m for m in spec.requires if importlib.util.find_spec(m) is None]
        if missing:
            raise ValueError(f"logger {name!r} needs {missing}, which is not installed")
        loggers.append(spec.build(os.path.join(out_dir, "logs")))
    return loggers


def format_value(v: Any) -> Any:
    """A CSV cell: floats with 6 significant digits, non-finite floats as empty cells."""
    if isinstance(v, float):
        return "" if not math.isfinite(v) else f"{v:.6g}"
    return v


class RunLogger:
    """Appends rows to ``metrics.csv`` and forwards their scalars to TorchRL loggers.

    Args:
        out_dir (str, optional): the run directory; ``None`` writes no file.
        loggers (sequence): TorchRL loggers (anything with ``log_scalar(name, value, step=)``).
    """

    def __init__(self, out_dir: str | None, loggers: Sequence[Any] = ()) -> None:
        self.out_dir = out_dir
        self.loggers = list(loggers)
        self._columns: list[str] | None = None

    @property
    def csv_path(self) -> str | None:
        return None if self.out_dir is None else os.path.join(self.out_dir, "metrics.csv")

    def log(self, row: Mapping[str, Any], *, step: int) -> None:
        """Writes ``row`` as a CSV line; sends its finite numbers to the loggers at ``step``."""
        if self.csv_path is not None:
            self._append_csv(row)
        for logger in self.loggers:
            for k, v in row.items():
                if isinstance(v, (int, float)) and math.isfinite(v):
                    logger.log_scalar(k, v, step=step)

    def truncate(self, n_rows: int) -> None:
        """Keeps the first ``n_rows`` rows: a resumed run rewrites those after its checkpoint."""
        path = self.csv_path
        if path is None:
            return
        self._columns = self._read_columns(path)
        if self._columns is not None:
            self._write(path, self._read_rows(path)[:n_rows])

    def _append_csv(self, row: Mapping[str, Any]) -> None:
        path = self.csv_path
        if self._columns is None:
            os.makedirs(self.out_dir, exist_ok=True)
            self._columns = self._read_columns(path) or list(row)
        new = [k for k in row if k not in self._columns]
        if new:
            # A column that appears later (first evaluation, first attention snapshot): rewrite
            # the file with the wider header so every row keeps one schema.
            self._columns += new
            self._write(path, self._read_rows(path))
        exists = os.path.exists(path)
        with open(path, "a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=self._columns, restval="")
            if not exists:
                writer.writeheader()
            writer.writerow({k: format_value(v) for k, v in row.items()})
            f.flush()
            os.fsync(f.fileno())

    @staticmethod
    def _read_columns(path: str) -> list[str] | None:
        if not os.path.exists(path):
            return None
        with open(path, newline="") as f:
            header = next(csv.reader(f), None)
        return list(header) if header else None

    @staticmethod
    def _read_rows(path: str) -> list[dict]:
        if not os.path.exists(path):
            return []
        with open(path, newline="") as f:
            return list(csv.DictReader(f))

    def _write(self, path: str, rows: list[dict]) -> None:
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=self._columns, restval="")
        writer.writeheader()
        for r in rows:
            writer.writerow(r)
        atomic_write_bytes(path, buf.getvalue().encode())


def _duration(seconds: float) -> str:
    seconds = int(max(seconds, 0))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s"


class ProgressReporter:
    """Progress of a run: a tqdm bar on a terminal, else a line every ``every_s`` seconds.

    Without a terminal (``nohup``, a cluster job, a redirected log) a bar would print nothing
    readable, so each line says episodes, frames/s, updates/s, the ETA and the latest return.

    Args:
        total (int): episodes of the whole run.
        initial (int): episodes done already (a resumed run).

    Keyword Args:
        tty (bool, optional): draw the bar; defaults to whether ``stream`` is a terminal.
        every_s (float): seconds between two lines without a terminal. Defaults to ``30``.
        stream: where to write. Defaults to ``sys.stderr``.

    Examples:
        >>> import io
        >>> out = io.StringIO()
        >>> p = ProgressReporter(100, 0, tty=False, every_s=0, stream=out)
        >>> p.update({"episodes": 25, "transitions": 625, "updates": 20, "wall_time": 10.0},
        ...          {"train_return": -3.5})
        >>> print(out.getvalue().strip())
        progress: episode 25/100 (25%), 62 frames/s, 2.0 updates/s, ETA 0m30s, return -3.50
    """

    def __init__(
        self,
        total: int,
        initial: int = 0,
        *,
        tty: bool | None = None,
        every_s: float = 30.0,
        stream=None,
    ) -> None:
        import sys
        import time

        self.stream = stream if stream is not None else sys.stderr
        self.total = total
        self.every_s = every_s
        self._clock = time.monotonic
        self._last_line = -float("inf")
        self.tty = self.stream.isatty() if tty is None else tty
        self.bar = None
        if self.tty:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=total, initial=initial, unit="ep", dynamic_ncols=True)
        self._episodes = initial

    def update(self, counters: Mapping[str, Any], row: Mapping[str, Any] | None = None) -> None:
        """At an episode boundary: the counters so far and the latest log row, if any."""
        episodes = int(counters["episodes"])
        wall = max(float(counters["wall_time"]), 1e-9)
        ret = (row or {}).get("train_return")
        if self.bar is not None:
            self.bar.update(episodes - self._episodes)
            if row:
                self.bar.set_postfix(
                    ret=f"{row['train_return']:.2f}", fps=f"{counters['transitions'] / wall:.0f}"
                )
        elif self._clock() - self._last_line >= self.every_s or episodes >= self.total:
            self._last_line = self._clock()
            eta = (self.total - episodes) * wall / max(episodes, 1)
            line = (
                f"progress: episode {episodes}/{self.total} ({100 * episodes / self.total:.0f}%), "
                f"{counters['transitions'] / wall:.0f} frames/s, "
                f"{counters['updates'] / wall:.1f} updates/s, ETA {_duration(eta)}"
            )
            if ret is not None and math.isfinite(ret):
                line += f", return {ret:.2f}"
            print(line, file=self.stream, flush=True)
        self._episodes = episodes

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
