"""PettingZoo ``ParallelEnv`` shells over the batched scenarios, one world each.

Each env owns a one-world state, a one-world :class:`envs.streams.RandomStreams` seeded by
``reset(seed=...)``, and a step counter; everything else is the scenario's batched code run with
``B = 1``, so an env seeded with ``s`` follows exactly the trajectory of world ``k`` of a batch
whose stream ``k`` is seeded with ``s`` (given the same actions).
"""

from __future__ import annotations

from typing import Any, Mapping, Optional

import numpy as np
from gymnasium import logger, spaces
from pettingzoo import ParallelEnv

from .registry import ENV_NAMES, scenario_class, scenario_options
from .rover_tower import RoverTowerScenario
from .scenario import BatchedScenario, check_count
from .streams import RandomStreams
from .treasure_collection import GroupedTreasureCollectionScenario, TreasureCollectionScenario

__all__ = [
    "ENV_NAMES",
    "GroupedTreasureCollectionEnv",
    "RoverTowerEnv",
    "ScenarioParallelEnv",
    "TreasureCollectionEnv",
    "make_env",
]

RENDER_MODES = ("rgb_array",)


class ScenarioParallelEnv(ParallelEnv):
    """A PettingZoo parallel env running one world of a :class:`BatchedScenario`.

    Discrete actions, float64 ``Box`` observations, no termination, truncation of every agent
    after ``max_cycles`` steps (after which ``agents`` is empty until the next reset).

    Args:
        scenario: the batched scenario to run.
        max_cycles: steps per episode (may also be changed later through the attribute).
        render_mode: ``None`` or ``"rgb_array"``.

    ``reset(seed=s)`` restarts the env's random stream from ``s``; ``reset()`` continues it.
    ``reset(options={"world_state": ws})`` starts from ``ws`` (layout of :meth:`world_state`)
    and draws nothing; other option keys are ignored.

    Example:
        >>> from envs.rover_tower import RoverTowerScenario
        >>> env = ScenarioParallelEnv(RoverTowerScenario(), max_cycles=25)
        >>> obs, infos = env.reset(seed=0)
        >>> obs["tower_0"].shape
        (8,)
    """

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 10, "is_parallelizable": True}

    def __init__(
        self,
        scenario: BatchedScenario,
        max_cycles: Optional[int] = None,
        render_mode: Optional[str] = None,
    ) -> None:
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ValueError(
                f"render_mode must be None or one of {list(RENDER_MODES)}, got {render_mode!r}"
            )
        self.scenario = scenario
        self.metadata = dict(self.metadata, name=scenario.name)
        self.render_mode = render_mode
        self.max_cycles = scenario.episode_length if max_cycles is None else max_cycles
        self.possible_agents = list(scenario.agents)
        self.agents: list[str] = []
        self._where: dict[str, tuple[str, int]] = {}
        self._index = {name: i for i, name in enumerate(self.possible_agents)}
        self._observation_spaces: dict[str, spaces.Box] = {}
        self._action_spaces: dict[str, spaces.Discrete] = {}
        for role, names in scenario.groups.items():
            for i, name in enumerate(names):
                self._where[name] = (role, i)
                self._observation_spaces[name] = spaces.Box(
                    -np.inf, np.inf, (scenario.obs_dims[role],), np.float64
                )
                self._action_spaces[name] = spaces.Discrete(scenario.n_actions[role])
        self._n_actions = np.array(
            [scenario.n_actions[self._where[a][0]] for a in self.possible_agents]
        )
        self._state: Optional[dict[str, np.ndarray]] = None
        self._streams: Optional[RandomStreams] = None
        self._t = 0

    @property
    def max_cycles(self) -> int:
        """Steps per episode; every agent is truncated at this step."""
        return self._max_cycles

    @max_cycles.setter
    def max_cycles(self, value: int) -> None:
        self._max_cycles = check_count("max_cycles", value)

    def observation_space(self, agent: str) -> spaces.Box:
        """The (cached) observation space of ``agent``."""
        try:
            return self._observation_spaces[agent]
        except KeyError:
            raise ValueError(f"unknown agent {agent!r}; agents are {self.possible_agents}")

    def action_space(self, agent: str) -> spaces.Discrete:
        """The (cached) action space of ``agent``."""
        try:
            return self._action_spaces[agent]
        except KeyError:
            raise ValueError(f"unknown agent {agent!r}; agents are {self.possible_agents}")

    def _split(self, obs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {name: obs[role][0, i] for name, (role, i) in self._where.items()}

    def reset(
        self, seed: Optional[int] = None, options: Optional[dict[str, Any]] = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        """Start an episode; see the class docstring for ``seed`` and ``options``."""
        if seed is not None or self._streams is None:
            if self._streams is None:
                self._streams = RandomStreams([seed])
            else:
                self._streams.reseed([seed])
        if self._state is None:
            self._state = self.scenario.new_state(1)
        world_state = None if options is None else options.get("world_state")
        if world_state is not None:
            self.scenario.set_world_state(self._state, 0, world_state)
        else:
            self.scenario.reset_worlds(self._state, self._streams)
        self._t = 0
        self.agents = list(self.possible_agents)
        obs = self._split(self.scenario.observe(self._state))
        return obs, {a: {} for a in self.agents}

    def _action_array(self, actions: Mapping[str, Any]) -> np.ndarray:
        out = np.zeros((1, len(self.possible_agents)), dtype=np.int64)
        for name, action in actions.items():
            i = self._index.get(name)
            if i is None:
                raise ValueError(f"action for unknown agent {name!r}; agents are {self.agents}")
            if not isinstance(action, (int, np.integer)) or isinstance(action, bool):
                arr = np.asarray(action)
                if arr.size != 1 or arr.dtype.kind not in "iu":
                    raise ValueError(
                        f"action of {name!r} must be one integer in 0..{self._n_actions[i] - 1},"
                        f" got {action!r}"
                    )
                action = arr.reshape(-1)[0]
            if not 0 <= action < self._n_actions[i]:
                raise ValueError(
                    f"action of {name!r} must be in 0..{self._n_actions[i] - 1}, got {action!r}"
                )
            out[0, i] = action
        return out

    def step(self, actions: Mapping[str, Any]):
        """Advance one step. Agents missing from ``actions`` take action 0 (no-op / symbol 0).

        Returns:
            ``(observations, rewards, terminations, truncations, infos)``, dicts keyed by agent.
        """
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        if not self.agents:
            raise RuntimeError("the episode is over (every agent is truncated); call reset()")
        act = self._action_array(actions)
        self._state, obs, rewards = self.scenario.step(self._state, act, self._streams)
        self._t += 1
        agents = self.agents
        observations = self._split(obs)
        rew = rewards[0].tolist()
        rewards_d = dict(zip(self.possible_agents, rew))
        truncated = self._t >= self._max_cycles
        terminations = dict.fromkeys(agents, False)
        truncations = dict.fromkeys(agents, truncated)
        infos = {a: {} for a in agents}
        if truncated:
            self.agents = []
        return observations, rewards_d, terminations, truncations, infos

    def world_state(self) -> dict[str, np.ndarray]:
        """A copy of the current world as a dict of numpy arrays (the scenario's
        ``state_fields``; the layout ``reset(options={"world_state": ...})`` accepts)."""
        if self._state is None:
            raise RuntimeError("call reset() before world_state()")
        return self.scenario.get_world_state(self._state, 0)

    def render(self) -> Optional[np.ndarray]:
        """An ``[H, W, 3]`` uint8 frame of the current world (``render_mode="rgb_array"``)."""
        if self.render_mode is None:
            logger.warn("render() called with render_mode=None; pass render_mode='rgb_array'")
            return None
        from .render import render_frame  # keeps PIL out of the import of the envs

        return render_frame(self.scenario.name, self.world_state())

    def close(self) -> None:
        """Nothing to release (no window is ever opened)."""


class RoverTowerEnv(ScenarioParallelEnv):
    """Rover-Tower (MAAC's ``multi_speaker_listener``): agents ``rover_0..3``, ``tower_0..3``.

    Args:
        max_cycles: steps per episode (MAAC: 25).
        render_mode: ``None`` or ``"rgb_array"``.

    Example:
        >>> env = RoverTowerEnv()
        >>> obs, _ = env.reset(seed=1)
        >>> obs, rew, term, trunc, info = env.step({a: 1 for a in env.agents})
        >>> obs["rover_0"].shape, int(env.action_space("tower_0").n)
        ((13,), 5)
    """

    def __init__(self, max_cycles: int = 25, render_mode: Optional[str] = None) -> None:
        max_cycles = check_count("max_cycles", max_cycles)
        super().__init__(RoverTowerScenario(episode_length=max_cycles), max_cycles, render_mode)


class TreasureCollectionEnv(ScenarioParallelEnv):
    """Cooperative Treasure Collection (MAAC's ``fullobs_collect_treasure``): agents
    ``collector_0..``, ``deposit_0..``.

    Args:
        n_collectors: number of collectors (MAAC: 6).
        n_deposits: number of deposits and treasure colours (MAAC: 2).
        n_treasures: number of treasures (MAAC: 6).
        max_cycles: steps per episode (MAAC: 100).
        render_mode: ``None`` or ``"rgb_array"``.

    Example:
        >>> env = TreasureCollectionEnv()
        >>> obs, _ = env.reset(seed=1)
        >>> obs["collector_0"].shape, obs["deposit_0"].shape
        ((86,), (84,))
    """

    def __init__(
        self,
        n_collectors: int = 6,
        n_deposits: int = 2,
        n_treasures: int = 6,
        max_cycles: int = 100,
        render_mode: Optional[str] = None,
    ) -> None:
        max_cycles = check_count("max_cycles", max_cycles)
        super().__init__(
            TreasureCollectionScenario(n_collectors, n_deposits, n_treasures, max_cycles),
            max_cycles,
            render_mode,
        )


class GroupedTreasureCollectionEnv(ScenarioParallelEnv):
    """Grouped CTC (the SparseMAAC paper's): agents ``collector_0..``, ``deposit_0..``; agent
    ``k`` of a role is in team ``k // 2``, deposit ``k`` accepts colour ``k % 2``.

    Args:
        n_teams: number of teams (the paper: 2).
        max_cycles: steps per episode (100).
        render_mode: ``None`` or ``"rgb_array"``.

    Example:
        >>> env = GroupedTreasureCollectionEnv()
        >>> obs, _ = env.reset(seed=1)
        >>> sorted(env.world_state())[:3], obs["deposit_3"].shape
        (['agent_pos', 'agent_vel', 'holding'], (104,))
    """

    def __init__(
        self, n_teams: int = 2, max_cycles: int = 100, render_mode: Optional[str] = None
    ) -> None:
        max_cycles = check_count("max_cycles", max_cycles)
        super().__init__(
            GroupedTreasureCollectionScenario(n_teams, max_cycles), max_cycles, render_mode
        )


# Options every env takes besides its scenario's (whose episode_length is max_cycles).
_ENV_OPTIONS = ("max_cycles", "render_mode")


def make_env(name: str, **kwargs) -> ScenarioParallelEnv:
    """Build the PettingZoo env of a registered scenario (see :data:`ENV_NAMES`) by name.

    The env is a :class:`ScenarioParallelEnv` over ``scenario_class(name)(**options)``, its
    episode length the scenario's default unless ``max_cycles`` is given; it behaves exactly as
    the scenario's named class (:class:`RoverTowerEnv`, ...) with the same options.

    Args:
        name: a registered name: ``"rover_tower"``, ``"treasure_collection"``,
            ``"grouped_treasure_collection"``, or one added with
            :func:`envs.registry.register_scenario`.
        **kwargs: ``max_cycles`` (steps per episode), ``render_mode`` (``None`` or
            ``"rgb_array"``) and the scenario's constructor options (e.g. ``n_teams``), bar
            ``episode_length``.

    Raises:
        ValueError: for an unknown name (listing the valid ones) or a bad option.

    Example:
        >>> env = make_env("grouped_treasure_collection", n_teams=3)
        >>> len(env.possible_agents)
        12
    """
    cls = scenario_class(name, what="env")
    options = scenario_options(name)
    unknown = [k for k in kwargs if k not in _ENV_OPTIONS and k not in options]
    if unknown:
        raise ValueError(
            f"bad option for {name!r}: unexpected option(s) {unknown}; its options are "
            f"{list(_ENV_OPTIONS) + list(options)}"
        )
    render_mode = kwargs.pop("render_mode", None)
    max_cycles = None
    if "max_cycles" in kwargs:
        max_cycles = check_count("max_cycles", kwargs.pop("max_cycles"))
        kwargs["episode_length"] = max_cycles
    try:
        scenario = cls(**kwargs)
    except TypeError as err:
        raise ValueError(f"bad option for {name!r}: {err}") from None
    return ScenarioParallelEnv(scenario, max_cycles, render_mode)
