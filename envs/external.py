"""Any PettingZoo parallel env as a batched TorchRL env, seeded as the paper's envs are.

:func:`make_pettingzoo_env` loads a factory by import path (``"mypkg.envs:make_env"`` or a
dotted path), checks what it returns (a PettingZoo ``ParallelEnv`` with discrete action spaces)
and runs ``num_envs`` worlds in a ``SerialEnv`` of :class:`envs.torchrl.MAACPettingZooWrapper`
(or in ``workers`` processes, :mod:`envs.workers`), world ``k`` seeded ``seed + 1000 k``.
Agents are grouped by their name before a trailing ``_<int>`` (``scout_0``, ``scout_1`` →
``scout``) unless a ``group_map`` is given.

Each world's env is wrapped in :class:`EpisodeSeeded`: every episode after the first starts
with ``reset(seed=base + 1_000_003 · episode)``, so the worlds' random streams are a counter
that :func:`envs.torchrl.env_rng_state` saves and restores, and a resumed run repeats the
uninterrupted one exactly for any env whose ``reset(seed=...)`` fixes its randomness.

Example:
    >>> env = make_pettingzoo_env("mpe2.simple_spread_v3:parallel_env", kwargs={"N": 3},
    ...                           num_envs=2, seed=0)
    >>> env.group_map
    {'agent': ['agent_0', 'agent_1', 'agent_2']}
    >>> env.rollout(3)["agent", "observation"].shape
    torch.Size([2, 3, 3, 18])
"""

from __future__ import annotations

import importlib
import inspect
import math
import re
import types
from collections.abc import Mapping, Sequence
from typing import Any, Callable, Optional

from gymnasium.spaces import Box, Discrete, MultiDiscrete
from pettingzoo import ParallelEnv

__all__ = [
    "EpisodeSeeded",
    "action_kind",
    "check_parallel_env",
    "group_by_name",
    "load_factory",
    "make_pettingzoo_env",
]

EPISODE_SEED_STRIDE = 1_000_003
# callables a PettingZoo env module offers, in the order a factory is suggested
_FACTORY_NAMES = ("parallel_env", "env", "raw_env")
_TRAILING_INDEX = re.compile(r"^(.*)_(\d+)$")


def load_factory(path: str) -> Callable[..., Any]:
    """The callable named ``"module:attribute"`` (or ``"module.attribute"``).

    Raises:
        ValueError: the path is malformed, its module cannot be imported, or it names no
            callable (a module names a callable of its own when it has one, e.g. PettingZoo's
            ``parallel_env``: ``mpe2.simple_spread_v3`` suggests
            ``mpe2.simple_spread_v3:parallel_env``).

    Examples:
        >>> callable(load_factory("mpe2.simple_spread_v3:parallel_env"))
        True
        >>> load_factory("mpe2.no_such_module:make")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: env.factory='mpe2.no_such_module:make': cannot import module ...
        >>> load_factory("mpe2.simple_spread_v3")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: env.factory='mpe2.simple_spread_v3' names a module, not a callable: ...
    """
    if not isinstance(path, str) or not path.strip():
        raise ValueError(f"env.factory={path!r}: expected 'module:callable' or 'module.callable'")
    module_name, sep, attr = path.partition(":")
    if not sep:
        module_name, _, attr = path.rpartition(".")
    if not module_name or not attr:
        raise ValueError(f"env.factory={path!r}: expected 'module:callable' or 'module.callable'")
    try:
        module = importlib.import_module(module_name)
    except Exception as err:  # the factory's own import errors are the user's to see
        reason = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise ValueError(
            f"env.factory={path!r}: cannot import module {module_name!r} ({reason})"
        ) from None
    factory = module
    for part in attr.split("."):
        factory = getattr(factory, part, None)
        if factory is None and not sep:  # "pkg.module" may name a submodule not imported yet
            try:
                factory = importlib.import_module(path)
            except Exception:
                factory = None
        if factory is None:
            raise ValueError(f"env.factory={path!r}: module {module_name!r} has no {attr!r}")
    if isinstance(factory, types.ModuleType):
        names = [n for n in _FACTORY_NAMES if callable(getattr(factory, n, None))]
        hint = (
            f"did you mean env.factory={factory.__name__}:{names[0]}?"
            if names
            else "expected 'module:callable'"
        )
        raise ValueError(f"env.factory={path!r} names a module, not a callable: {hint}")
    if not callable(factory):
        raise ValueError(f"env.factory={path!r}: {attr!r} is not callable")
    return factory


def group_by_name(agents: Sequence[str]) -> dict[str, list[str]]:
    """Agents grouped by their name before a trailing ``_<int>``, in first-seen order.

    Examples:
        >>> group_by_name(["scout_0", "scout_1", "base_0", "referee"])
        {'scout': ['scout_0', 'scout_1'], 'base': ['base_0'], 'referee': ['referee']}
    """
    groups: dict[str, list[str]] = {}
    for agent in agents:
        match = _TRAILING_INDEX.match(agent)
        groups.setdefault(match.group(1) if match else agent, []).append(agent)
    return groups


def _space_name(space) -> str:
    text = repr(space)
    return text if len(text) <= 80 else text[:77] + "..."


def action_kind(env: ParallelEnv, factory: str = "the factory") -> str:
    """``"discrete"`` or ``"continuous"``: the one kind of action space all agents of ``env`` have.

    Raises:
        ValueError: an agent's space is neither ``Discrete`` nor a bounded ``Box``
            (``MultiDiscrete`` included), or the agents' kinds differ.

    Examples:
        >>> from mpe2 import simple_spread_v3
        >>> action_kind(simple_spread_v3.parallel_env(continuous_actions=True))
        'continuous'
    """
    kinds = {}
    for agent in env.possible_agents:
        space = env.action_space(agent)
        if isinstance(space, Discrete):
            kinds[agent] = "discrete"
        elif isinstance(space, Box) and len(space.shape) == 1:
            bounded = bool(
                (space.low > -math.inf).all()
                and (space.high < math.inf).all()
                and (space.high > space.low).all()
            )
            if not bounded:
                raise ValueError(
                    f"env.factory={factory!r}: agent {agent!r} acts in {_space_name(space)}: "
                    "MAAC's continuous policies squash into finite bounds (low < high)"
                )
            kinds[agent] = "continuous"
        else:
            raise ValueError(
                f"env.factory={factory!r}: agent {agent!r} acts in {_space_name(space)}: MAAC "
                "takes Discrete or one-dimensional bounded Box action spaces"
                + (
                    " (MultiDiscrete: one Discrete per agent instead)"
                    if isinstance(space, MultiDiscrete)
                    else ""
                )
            )
    if len(set(kinds.values())) > 1:
        by_kind = {k: [a for a, v in kinds.items() if v == k] for k in sorted(set(kinds.values()))}
        raise ValueError(
            f"env.factory={factory!r}: the agents mix action kinds ({by_kind}): MAAC trains one "
            "kind per env, all Discrete or all Box"
        )
    return next(iter(kinds.values()), "discrete")


def check_parallel_env(env: Any, factory: str = "the factory") -> ParallelEnv:
    """``env`` if it is a PettingZoo ``ParallelEnv`` whose spaces MAAC can take.

    Every agent acts in a ``Discrete`` space, or every agent in a bounded ``Box``
    (:func:`action_kind`), and observes a ``Box`` (of any shape: trailing dimensions are
    flattened for the networks).

    Raises:
        TypeError: not a ``ParallelEnv``.
        ValueError: an action or observation space MAAC cannot take, naming the agent and the
            space.
    """
    if not isinstance(env, ParallelEnv):
        raise TypeError(
            f"env.factory={factory!r} returned a {type(env).__name__}: expected a PettingZoo "
            "ParallelEnv (for an AEC env, pettingzoo.utils.conversions.aec_to_parallel)"
        )
    action_kind(env, factory)
    for agent in env.possible_agents:
        space = env.observation_space(agent)
        if not isinstance(space, Box):
            raise ValueError(
                f"env.factory={factory!r}: agent {agent!r} observes {_space_name(space)}: MAAC "
                "takes Box observations of any shape (flatten a Dict or Tuple space in the "
                "factory, e.g. with gymnasium.spaces.flatten)"
            )
    return env


class _EpisodeCounter:
    """The random-stream state of an :class:`EpisodeSeeded` env (what checkpoints save)."""

    def __init__(self) -> None:
        self.base: Optional[int] = None
        self.episode = 0

    def state_dict(self) -> dict:
        return {"base": self.base, "episode": self.episode}

    def load_state_dict(self, state: Mapping) -> None:
        self.base, self.episode = state["base"], int(state["episode"])


class EpisodeSeeded(ParallelEnv):
    """A PettingZoo env whose every reset is seeded: ``base + 1_000_003 · episode``.

    ``reset(seed=s)`` sets the base and starts counting; a reset without a seed uses the next
    episode's seed. Its ``_streams`` (the counter) is what :func:`envs.torchrl.env_rng_state`
    records, as it records the paper envs' random streams.
    """

    def __init__(self, env: ParallelEnv) -> None:
        self.env = env
        self._streams = _EpisodeCounter()
        self.metadata = getattr(env, "metadata", {})
        self.possible_agents = list(env.possible_agents)
        self.render_mode = getattr(env, "render_mode", None)
        self._ended = None

    @property
    def agents(self) -> list[str]:
        # a world waiting for its round's end still lists its agents (the wrapper steps them)
        return self.possible_agents if self._ended is not None else self.env.agents

    def observation_space(self, agent):
        return self.env.observation_space(agent)

    def action_space(self, agent):
        return self.env.action_space(agent)

    def reset(self, seed=None, options=None):
        counter = self._streams
        if seed is not None:
            counter.base, counter.episode = int(seed), 0
        elif counter.base is not None:
            seed = (counter.base + EPISODE_SEED_STRIDE * counter.episode) % 2**31
        counter.episode += 1
        self._ended = None
        return self.env.reset(seed=seed, options=options)

    def step(self, actions):
        if self._ended is not None:  # the world ended before its round: it waits
            return self._ended
        out = self.env.step(actions)
        obs, rewards, terminations, truncations, infos = out
        if not self.env.agents and any(terminations.values()):
            # every agent is gone: later steps of the round repeat the last observation, with no
            # reward and the termination kept (SynchronousEpisodes stores none of them)
            self._ended = (
                dict(obs),
                {a: 0.0 for a in rewards},
                dict(terminations),
                dict(truncations),
                {a: {} for a in infos},
            )
        return out

    def render(self):
        return self.env.render()

    def close(self):
        return self.env.close()

    def __getattr__(self, name):  # anything else the wrapped env offers
        if name == "env":
            raise AttributeError(name)
        return getattr(self.env, name)


def _make_world(factory: str, kwargs: dict, seed, group_map, device: str):
    from envs.torchrl import MAACPettingZooWrapper

    env = check_parallel_env(load_factory(factory)(**kwargs), factory)
    return MAACPettingZooWrapper(EpisodeSeeded(env), seed=seed, group_map=group_map, device=device)


def with_step_limit(
    make: Callable[..., Any], kwargs: Mapping[str, Any], episode_length: int, name: str = ""
) -> dict:
    """``kwargs`` with ``max_cycles=episode_length`` when the factory takes PettingZoo's step
    limit, so that the episode length is given once.

    A factory declaring ``max_cycles`` gets it; one taking ``**kwargs`` only (PettingZoo's
    ``parallel_env`` wrappers) is asked once, and keeps ``kwargs`` as they are if it refuses
    the keyword; any other factory has no step limit of its own (the trainer checks that its
    episodes end at ``episode_length``).

    Raises:
        ValueError: ``kwargs`` holds a ``max_cycles`` other than ``episode_length``.

    Examples:
        >>> def make(n=2, max_cycles=25): ...
        >>> with_step_limit(make, {"n": 3}, 10)
        {'n': 3, 'max_cycles': 10}
        >>> with_step_limit(lambda n=2: None, {"n": 3}, 10)
        {'n': 3}
    """
    kwargs = dict(kwargs)
    if "max_cycles" in kwargs:
        if kwargs["max_cycles"] != episode_length:
            raise ValueError(
                f"env.kwargs.max_cycles={kwargs['max_cycles']} and env.episode_length="
                f"{episode_length}: give the episode length once, as env.episode_length"
            )
        return kwargs
    try:
        params = inspect.signature(make).parameters
    except (TypeError, ValueError):
        return kwargs
    if "max_cycles" in params:
        return {**kwargs, "max_cycles": episode_length}
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        try:
            make(**kwargs, max_cycles=episode_length).close()
        except TypeError as err:
            if "max_cycles" in str(err):
                return kwargs
            raise
        return {**kwargs, "max_cycles": episode_length}
    return kwargs


def make_pettingzoo_env(
    factory: str,
    *,
    kwargs: Optional[Mapping[str, Any]] = None,
    num_envs: int = 1,
    seed: Optional[int] = 0,
    group_map: Optional[Mapping[str, Sequence[str]]] = None,
    device: str = "cpu",
    episode_length: Optional[int] = None,
    workers: int = 1,
    mp_start_method: Optional[str] = None,
):
    """``num_envs`` worlds of the PettingZoo env ``factory(**kwargs)`` as one TorchRL env.

    Args:
        factory (str): import path of a callable returning a PettingZoo ``ParallelEnv``.

    Keyword Args:
        kwargs (Mapping, optional): the factory's keyword arguments.
        num_envs (int): worlds (the batch size). Defaults to ``1``.
        seed (int, optional): world ``k`` gets ``seed + 1000 k``. Defaults to ``0``.
        group_map (Mapping, optional): group name -> agent names; defaults to
            :func:`group_by_name` of the env's agents.
        device (str): device of the returned tensors. Defaults to ``"cpu"``.
        episode_length (int, optional): steps per episode; a factory that takes PettingZoo's
            ``max_cycles`` gets it (:func:`with_step_limit`). Defaults to ``None``.
        workers (int): worker processes stepping the worlds (TorchRL ``ParallelEnv``,
            ``num_envs / workers`` worlds each; :func:`envs.workers.batched_worlds`); ``1``
            steps them in this process (``SerialEnv``). Defaults to ``1``.
        mp_start_method (str, optional): the workers' start method. Defaults to ``None``
            (TorchRL's, ``"spawn"``).

    Raises:
        ValueError / TypeError: see :func:`load_factory` and :func:`check_parallel_env`; a
            ``group_map`` that does not cover every agent exactly once.
    """
    from envs.torchrl import _check_num_envs, _check_seed, world_seeds
    from envs.workers import batched_worlds, check_workers

    kwargs = dict(kwargs or {})
    num_envs = _check_num_envs(num_envs)
    seed = _check_seed(seed)
    workers = check_workers(workers, num_envs)
    make = load_factory(factory)
    if episode_length is not None:
        kwargs = with_step_limit(make, kwargs, episode_length, factory)
    probe = check_parallel_env(make(**kwargs), factory)
    agents = list(probe.possible_agents)
    probe.close()
    if group_map is None:
        group_map = group_by_name(agents)
    else:
        group_map = {g: list(names) for g, names in group_map.items()}
        listed = [a for names in group_map.values() for a in names]
        if sorted(listed) != sorted(agents):
            raise ValueError(
                f"env.group_map={group_map} must name each of the env's agents {agents} once"
            )
    env = batched_worlds(
        _make_world,
        [
            dict(factory=factory, kwargs=kwargs, seed=s, group_map=group_map, device=device)
            for s in world_seeds(seed, num_envs)
        ],
        workers=workers,
        device=device,
        mp_start_method=mp_start_method,
    )
    env.group_map = dict(group_map)
    return env
