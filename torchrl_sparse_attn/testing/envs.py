"""Small foreign PettingZoo envs for tests: agent groups of any sizes, random observations.

Example:
    >>> env = make_random_teams_env()
    >>> env.group_map
    {'scout': ['scout_0', 'scout_1'], 'base': ['base_0']}
    >>> td = env.rollout(3)
    >>> td["scout", "observation"].shape, td["base", "observation"].shape
    (torch.Size([3, 2, 6]), torch.Size([3, 1, 3]))
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping

import numpy as np
from gymnasium.spaces import Box, Discrete, Space
from pettingzoo import ParallelEnv

__all__ = ["DEFAULT_TEAMS", "RandomTeamsEnv", "make_random_teams_env"]

#: group prefix -> (n_agents, obs_dim, n_actions): two roles of different sizes.
DEFAULT_TEAMS = {"scout": (2, 6, 4), "base": (1, 3, 2)}


def _obs_shape(obs) -> tuple[int, ...]:
    return (int(obs),) if isinstance(obs, (int, np.integer)) else tuple(int(d) for d in obs)


def _action_space(actions) -> Space:
    return Discrete(int(actions)) if isinstance(actions, (int, np.integer)) else actions


class RandomTeamsEnv(ParallelEnv):
    """A PettingZoo ``ParallelEnv`` whose agents ``<group>_<k>`` observe uniform noise.

    Nothing here is one of the project's environments: it stands for a user's own env. Every
    agent gets reward 0 (1 with ``terminate_at``); episodes never end unless ``max_cycles``
    truncates them or ``terminate_at`` terminates them.

    Args:
        teams (Mapping[str, tuple]): group prefix -> ``(n_agents, obs, actions)``: ``obs`` an
            observation size or shape (e.g. ``(7, 7, 3)``), ``actions`` a number of discrete
            actions or any gymnasium action space (``Box``, ``MultiDiscrete``). Defaults to
            :data:`DEFAULT_TEAMS`.
        max_cycles (int, optional): truncate every episode after this many steps.
        terminate_at (int, optional): every agent terminates at this step of an episode (as
            SISL pursuit's when its evaders are caught), and each gets reward 1 per step.
    """

    metadata = {"name": "random_teams_v0", "render_modes": []}

    def __init__(
        self,
        teams: Mapping[str, tuple] | None = None,
        max_cycles: int | None = None,
        terminate_at: int | None = None,
    ) -> None:
        teams = dict(DEFAULT_TEAMS if teams is None else teams)
        self.possible_agents = [f"{g}_{k}" for g, (n, _, _) in teams.items() for k in range(n)]
        self.agents = list(self.possible_agents)
        self._sizes = {
            f"{g}_{k}": (_obs_shape(d), _action_space(a))
            for g, (n, d, a) in teams.items()
            for k in range(n)
        }
        self.max_cycles = max_cycles
        self.terminate_at = terminate_at
        self._t = 0
        self._rng = np.random.default_rng(0)

    def observation_space(self, agent: str) -> Box:
        return Box(-1.0, 1.0, self._sizes[agent][0], np.float32)

    def action_space(self, agent: str) -> Space:
        return self._sizes[agent][1]

    def _obs(self) -> dict[str, np.ndarray]:
        return {
            a: self._rng.uniform(-1, 1, self._sizes[a][0]).astype(np.float32) for a in self.agents
        }

    def reset(self, seed=None, options=None):
        self.agents = list(self.possible_agents)
        self._rng = np.random.default_rng(seed)
        self._t = 0
        return self._obs(), {a: {} for a in self.agents}

    def step(self, actions):
        self._t += 1
        truncated = self.max_cycles is not None and self._t >= self.max_cycles
        ends = self.terminate_at is not None and self._t >= self.terminate_at
        terminations = {a: ends for a in self.agents}
        truncations = {a: truncated and not ends for a in self.agents}
        rewards = {a: 0.0 if self.terminate_at is None else 1.0 for a in self.agents}
        out = (self._obs(), rewards, terminations, truncations, {a: {} for a in self.agents})
        if ends:
            self.agents = []  # PettingZoo: no agent is left once the episode has terminated
        return out


def make_random_teams_env(
    teams: Mapping[str, tuple] | None = None,
    *,
    max_cycles: int | None = None,
    seed: int = 0,
    **wrapper_kwargs,
):
    """A :class:`RandomTeamsEnv` through TorchRL's ``PettingZooWrapper`` (agents grouped by name).

    Keyword Args:
        max_cycles (int, optional): see :class:`RandomTeamsEnv`.
        seed (int): the wrapper's seed. Defaults to ``0``.
        **wrapper_kwargs: forwarded to ``PettingZooWrapper`` (e.g. ``categorical_actions``,
            ``use_mask``).
    """
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # TorchRL's "PettingZoo in TorchRL is tested" notice
        return PettingZooWrapper(
            RandomTeamsEnv(teams, max_cycles=max_cycles), seed=seed, **wrapper_kwargs
        )
