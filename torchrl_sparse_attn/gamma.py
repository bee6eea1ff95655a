"""γ of γ-sparsemax over training: fixed, annealed on a schedule, or learned per head.

:class:`GammaSchedule` gives γ as a function of the training episodes (``constant``, ``linear``
or ``exponential`` from ``start`` to ``final`` over ``anneal_episodes``, then ``final``). Being a
function of the episode counter that checkpoints save, a resumed run continues the schedule
exactly where it stopped. The trainer sets the critic's γ from it at every episode boundary
(:meth:`SparseAttentionCritic.set_gamma`).

:class:`LearnedGamma` holds one ``log γ`` per attention head, learned through the critic loss
(Correia et al., 2019 learn entmax's α per head the same way); γ = exp(log γ) stays > 0 and is
kept inside ``[gamma_min, gamma_max]`` by projecting ``log γ`` after every optimizer step.

Example:
    >>> s = GammaSchedule("linear", start=1.0, final=0.01, anneal_episodes=100)
    >>> [round(s(e), 4) for e in (0, 50, 100, 200)]
    [1.0, 0.505, 0.01, 0.01]
    >>> e = GammaSchedule("exponential", start=1.0, final=0.01, anneal_episodes=100)
    >>> [round(e(x), 4) for x in (0, 50, 100)]
    [1.0, 0.1, 0.01]
    >>> g = LearnedGamma(n_heads=2, init=0.1, gamma_min=0.01, gamma_max=1.0)
    >>> [round(x, 6) for x in g().tolist()]
    [0.1, 0.1]
"""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["GAMMA_SCHEDULES", "GammaSchedule", "LearnedGamma"]

#: the names of :class:`GammaSchedule`'s shapes
GAMMA_SCHEDULES = ("constant", "linear", "exponential")


def _positive(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{name} must be a positive number, got {value!r}")
    value = float(value)
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive finite number, got {value}")
    return value


class GammaSchedule:
    """γ as a function of the training episodes.

    Args:
        kind (str): ``"constant"`` (``start`` throughout), ``"linear"`` or ``"exponential"``
            (geometric) from ``start`` at episode 0 to ``final`` at ``anneal_episodes``.
        start (float): γ at episode 0, > 0.
        final (float, optional): γ from ``anneal_episodes`` on, > 0; required unless constant.
        anneal_episodes (int): episodes of the annealing, > 0 unless constant.

    Raises:
        ValueError: an unknown ``kind`` (listing the valid ones) or a bad value, named.
    """

    def __init__(
        self,
        kind: str = "constant",
        *,
        start: float,
        final: float | None = None,
        anneal_episodes: int = 0,
    ):
        if kind not in GAMMA_SCHEDULES:
            raise ValueError(
                f"gamma schedule {kind!r} is unknown: expected one of {GAMMA_SCHEDULES}"
            )
        self.kind = kind
        self.start = _positive(start, "the schedule's start gamma")
        if kind == "constant":
            self.final, self.anneal_episodes = self.start, 0
            return
        if final is None:
            raise ValueError(f"a {kind} gamma schedule needs a final gamma")
        self.final = _positive(final, "the schedule's final gamma")
        if isinstance(anneal_episodes, bool) or not isinstance(anneal_episodes, int):
            raise ValueError(f"anneal_episodes must be a positive integer, got {anneal_episodes!r}")
        if anneal_episodes < 1:
            raise ValueError(
                f"a {kind} gamma schedule needs anneal_episodes > 0, got {anneal_episodes}"
            )
        self.anneal_episodes = anneal_episodes

    def __call__(self, episodes: int) -> float:
        """γ after ``episodes`` training episodes."""
        if self.kind == "constant" or episodes >= self.anneal_episodes:
            return self.final
        frac = max(0.0, episodes / self.anneal_episodes)
        if self.kind == "linear":
            return self.start + frac * (self.final - self.start)
        return self.start * (self.final / self.start) ** frac

    def __repr__(self) -> str:
        if self.kind == "constant":
            return f"GammaSchedule('constant', start={self.start})"
        return (
            f"GammaSchedule({self.kind!r}, start={self.start}, final={self.final}, "
            f"anneal_episodes={self.anneal_episodes})"
        )


class LearnedGamma(nn.Module):
    """One learnable γ per attention head, stored as ``log γ``.

    Args:
        n_heads (int): attention heads.
        init (float): the initial γ of every head, inside the bounds.
        gamma_min (float): the smallest γ, > 0.
        gamma_max (float): the largest γ, > ``gamma_min``.
    """

    def __init__(self, n_heads: int, init: float, gamma_min: float, gamma_max: float):
        super().__init__()
        init = _positive(init, "the initial gamma")
        self.gamma_min = _positive(gamma_min, "gamma_min")
        self.gamma_max = _positive(gamma_max, "gamma_max")
        if not self.gamma_min < self.gamma_max:
            raise ValueError(f"gamma_min={gamma_min} must be below gamma_max={gamma_max}")
        if not self.gamma_min <= init <= self.gamma_max:
            raise ValueError(
                f"the initial gamma {init} is outside [gamma_min, gamma_max] = "
                f"[{gamma_min}, {gamma_max}]"
            )
        self.log_gamma = nn.Parameter(torch.full((n_heads,), math.log(init)))

    def forward(self) -> torch.Tensor:
        """``[heads]`` γ."""
        return self.log_gamma.exp()

    @torch.no_grad()
    def project_(self) -> None:
        """Clamp ``log γ`` into ``[log gamma_min, log gamma_max]`` (after an optimizer step)."""
        self.log_gamma.clamp_(math.log(self.gamma_min), math.log(self.gamma_max))

    def extra_repr(self) -> str:
        return f"heads={self.log_gamma.numel()}, bounds=[{self.gamma_min}, {self.gamma_max}]"
