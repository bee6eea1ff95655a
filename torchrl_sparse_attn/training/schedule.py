"""When MAAC collects, updates, evaluates, logs and saves.

:class:`MAACSchedule` is the reference code's budget and update rule; :class:`Every` is the
"every N episodes (or updates)" trigger the trainer uses for evaluation, logging, attention
snapshots and checkpoints, with its state kept in a counters mapping (so checkpoints carry it).

Example:
    >>> sched = MAACSchedule(episodes=24, episode_length=25, num_envs=12, batch_size=1024)
    >>> counts = sched.counts()
    >>> counts["env_steps"], counts["transitions"]
    (50, 600)
    >>> counters = {}
    >>> log = Every(counters, "next_log", 120)
    >>> log.due(100), log.due(120)
    (False, True)
    >>> log.advance(250); counters["next_log"]
    360
"""

from __future__ import annotations

import math
from collections.abc import MutableMapping
from dataclasses import dataclass

import numpy as np

__all__ = ["Every", "MAACSchedule"]


@dataclass
class MAACSchedule:
    """When MAAC collects, updates and stops.

    Args:
        episodes (int): training episodes, summed over worlds (MAAC runs
            ``ceil(episodes / num_envs)`` synchronous rounds of ``num_envs`` episodes).
        episode_length (int): steps per episode.
        num_envs (int): worlds stepped together.
        steps_per_update (int): transitions between two rounds of updates. Defaults to ``100``.
        num_updates (int): updates per round. Defaults to ``4``.
        batch_size (int): transitions per update; updates start once the buffer holds this many.
            Defaults to ``1024``.
    """

    episodes: int
    episode_length: int
    num_envs: int
    steps_per_update: int = 100
    num_updates: int = 4
    batch_size: int = 1024

    def __post_init__(self) -> None:
        for name in (
            "episodes",
            "episode_length",
            "num_envs",
            "steps_per_update",
            "num_updates",
            "batch_size",
        ):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(
                    f"MAACSchedule.{name}={value!r} is invalid: expected an integer >= 1"
                )

    @property
    def rounds(self) -> int:
        """Synchronous episode rounds (all worlds reset together)."""
        return math.ceil(self.episodes / self.num_envs)

    @property
    def env_steps(self) -> int:
        """Batched env steps (each advances every world by one step)."""
        return self.rounds * self.episode_length

    def update_due(self, transitions: int, buffer_len: int) -> bool:
        """MAAC's test after a step: ``t % steps_per_update < num_envs``, with a full batch."""
        return buffer_len >= self.batch_size and transitions % self.steps_per_update < self.num_envs

    def counts(self) -> dict[str, int]:
        """Env steps, transitions, update rounds and updates of a whole run, without running it."""
        rounds = 0
        for step in range(1, self.env_steps + 1):
            t = step * self.num_envs
            rounds += self.update_due(t, t)
        return {
            "env_steps": self.env_steps,
            "transitions": self.env_steps * self.num_envs,
            "episodes": self.rounds * self.num_envs,
            "update_rounds": rounds,
            "updates": rounds * self.num_updates,
            "target_updates": rounds * self.num_updates,
        }


class Every:
    """A trigger at every multiple of ``period`` of a counter (episodes, updates); 0 = never.

    The next threshold lives in ``counters[key]`` (created at ``period``, or ``-1`` when the
    trigger is off), so saving and restoring the counters saves and restores the trigger.

    Args:
        counters (MutableMapping): where the next threshold is kept.
        key (str): its entry.
        period (int): the interval, ``>= 0``.
    """

    def __init__(self, counters: MutableMapping, key: str, period: int) -> None:
        if isinstance(period, bool) or not isinstance(period, (int, np.integer)) or period < 0:
            raise ValueError(f"{key}: period={period!r} is invalid: expected an integer >= 0")
        self.counters = counters
        self.key = key
        self.period = int(period)
        counters.setdefault(key, self.period if self.period else -1)

    def due(self, value: int) -> bool:
        """Whether ``value`` has reached the next threshold (never when the period is 0)."""
        return self.period > 0 and value >= self.counters[self.key]

    def advance(self, value: int) -> None:
        """Moves the threshold past ``value`` (skipping any thresholds ``value`` jumped over)."""
        while self.period and self.counters[self.key] <= value:
            self.counters[self.key] += self.period
