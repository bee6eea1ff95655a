"""What a run directory holds, read from its files alone: finished, resumable, or new.

A sweep re-run with ``resume=auto`` decides each job from this before it writes anything: a run
that reached its requested budget is skipped, one with a checkpoint resumes, the rest start.

Example:
    >>> import tempfile
    >>> d = tempfile.mkdtemp()
    >>> run_state(d, episodes=24)
    'new'
"""

from __future__ import annotations

import os
import shutil

from .checkpoint import CheckpointError, safe_load
from .run_checkpoint import CHECKPOINT_DIR

__all__ = ["STALE_OUTPUTS", "clear_stale_outputs", "finished_episodes", "run_state"]

#: what a started run writes before its first checkpoint (restarting, it writes them anew)
STALE_OUTPUTS = (
    "metrics.csv",
    "attention",
    "buffer",
    "logs",
    "config.yaml",
    "final_model.pt",
    "commits.txt",
)


def finished_episodes(run_dir: str) -> int | None:
    """The episodes of the run's ``final_model.pt``, or ``None`` without one."""
    path = os.path.join(run_dir, "final_model.pt")
    if not os.path.isfile(path):
        return None
    try:
        return int(safe_load(path, what=f"model {path!r}")["episodes"])
    except (CheckpointError, KeyError, TypeError, ValueError):
        return None


def run_state(run_dir: str, episodes: int) -> str:
    """``finished`` (its final model has ``episodes`` or more), ``resumable`` (a checkpoint),
    else ``new`` (nothing, or what a run killed before its first checkpoint left)."""
    done = finished_episodes(run_dir)
    if done is not None and done >= episodes:
        return "finished"
    checkpoints = os.path.join(run_dir, CHECKPOINT_DIR)
    if os.path.isdir(checkpoints) and any(
        n.startswith("checkpoint-") for n in os.listdir(checkpoints)
    ):
        return "resumable"
    return "new"


def clear_stale_outputs(run_dir: str) -> list[str]:
    """Removes the outputs of a run that left no checkpoint (its rows would mix with the new
    run's); returns what was removed."""
    removed = []
    for name in STALE_OUTPUTS:
        path = os.path.join(run_dir, name)
        if os.path.isdir(path):
            shutil.rmtree(path)
        elif os.path.exists(path):
            os.remove(path)
        else:
            continue
        removed.append(name)
    return removed
