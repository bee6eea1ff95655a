"""A trainer hook given through the config, for the tests of ``hooks=[...]``.

Example:
    >>> import types
    >>> trainer = types.SimpleNamespace(counters={"updates": 3}, out_dir=None)
    >>> hook = record_updates(trainer)
    >>> hook(); hook.seen
    [3]
"""

from __future__ import annotations

import os

__all__ = ["record_updates"]


def record_updates(trainer):
    """A ``post_optim`` hook: records the trainer's update count after each update (in
    ``<out_dir>/hook_updates.txt`` when the trainer has a run directory)."""

    def hook() -> None:
        hook.seen.append(int(trainer.counters["updates"]))
        if trainer.out_dir is not None:
            with open(os.path.join(trainer.out_dir, "hook_updates.txt"), "a") as f:
                f.write(f"{hook.seen[-1]}\n")

    hook.seen = []
    return hook
