"""Batched TorchRL environments for Rover-Tower, CTC, Grouped CTC and any registered scenario.

Two backends with the same specs, keys and trajectories:

* ``"pettingzoo"``: each world is the PettingZoo ``ParallelEnv`` of :mod:`envs.parallel_env`
  behind TorchRL's ``PettingZooWrapper``, batched by ``SerialEnv`` (or TorchRL's
  ``ParallelEnv``). The reference: every step goes through the PettingZoo API.
* ``"vectorized"``: :class:`VectorizedParticleEnv`, a native ``EnvBase`` stepping all worlds at
  once through the batched scenario core, with no Python work per world in a step.

Keys, for each role ``g`` (``rover``/``tower`` or ``collector``/``deposit``) with ``n_g``
agents and a batch of ``B`` worlds: ``(g, "observation")`` ``[B, n_g, obs_dim]`` (float32 by
default), ``(g, "action")`` ``[B, n_g]`` int64 categorical, and under ``"next"``
``(g, "reward")`` ``[B, n_g, 1]`` float32 and ``(g, "done" | "terminated" | "truncated")``
``[B, n_g, 1]`` bool, plus the root ``"done"``, ``"terminated"``, ``"truncated"`` ``[B, 1]``.
Episodes are truncated after the env's ``max_cycles`` steps and never terminate.

Seeding follows MAAC: world ``k`` of a batch seeded ``s`` is seeded ``s + 1000 * k``, both at
construction and on ``set_seed(s)``, and its next reset restarts its stream from that seed,
exactly as a lone PettingZoo env's ``reset(seed=s + 1000 * k)``.

This module is ``envs.torchrl``; ``import torchrl`` inside it still finds the real TorchRL
(Python 3 imports are absolute). Import it as ``from envs.torchrl import make_torchrl_env``;
never run this file as a script, which would put ``envs/`` first on ``sys.path``.
"""

from __future__ import annotations

import warnings
from typing import Optional

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, SerialEnv, TransformedEnv
from torchrl.envs.libs.pettingzoo import PettingZooWrapper

from .parallel_env import ScenarioParallelEnv, make_env
from .registry import scenario_class
from .streams import RandomStreams
from .workers import (
    batched_worlds,
    check_workers,
    repeat_world_resets,
    workers_of,
    world_rng_states,
)

__all__ = [
    "BACKENDS",
    "SEED_STRIDE",
    "MAACPettingZooWrapper",
    "VectorizedParticleEnv",
    "make_torchrl_env",
    "world_seeds",
]

#: The values ``make_torchrl_env(backend=...)`` accepts.
BACKENDS = ("pettingzoo", "vectorized")
#: World ``k`` of a batch seeded ``s`` is seeded ``s + SEED_STRIDE * k`` (MAAC's scheme).
SEED_STRIDE = 1000

_PZ_VERSION_WARNING = "PettingZoo in TorchRL is tested"


def _check_seed(seed) -> Optional[int]:
    if seed is None:
        return None
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)):
        raise ValueError(f"seed must be an int or None, got {seed!r}")
    return int(seed)


def _check_num_envs(num_envs) -> int:
    if isinstance(num_envs, (bool, np.bool_)) or not isinstance(num_envs, (int, np.integer)):
        raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
    if num_envs < 1:
        raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
    return int(num_envs)


def _check_name(name) -> str:
    scenario_class(name, what="env")  # raises, listing the registered names
    return name


def _check_obs_dtype(dtype) -> torch.dtype:
    if dtype not in (torch.float32, torch.float64):
        raise ValueError(f"observation_dtype must be torch.float32 or torch.float64, got {dtype!r}")
    return dtype


def world_seeds(seed: Optional[int], num_envs: int) -> list[Optional[int]]:
    """The per-world seeds of a batch: ``seed + 1000 * k`` (all ``None`` if ``seed`` is ``None``).

    Args:
        seed: the batch seed.
        num_envs: the number of worlds.

    Returns:
        One seed per world.

    Examples:
        >>> world_seeds(7, 3)
        [7, 1007, 2007]
    """
    seed = _check_seed(seed)
    num_envs = _check_num_envs(num_envs)
    if seed is None:
        return [None] * num_envs
    return [seed + SEED_STRIDE * k for k in range(num_envs)]


class MAACPettingZooWrapper(PettingZooWrapper):
    """``PettingZooWrapper`` for one world, with MAAC seeding and a chosen observation dtype.

    Three departures from the stock wrapper, all so that a ``SerialEnv``/``ParallelEnv`` of
    these matches the vectorized backend:

    * ``set_seed(s)`` returns ``s + 1000`` as the next worker's seed, so that the batched env's
      seed chain gives world ``k`` the seed ``s + 1000 * k`` (TorchRL's default chain derives
      seeds by hashing);
    * a seed, given at construction or by ``set_seed``, is applied by the *next* reset
      (``reset(seed=s)`` on the PettingZoo env) instead of an immediate extra reset, so that
      the first episode after seeding is the one ``reset(seed=s)`` gives;
    * observations are cast to ``observation_dtype`` (the PettingZoo spaces are float64).

    Args:
        env: one of the ``envs`` PettingZoo envs (any ``ScenarioParallelEnv``).

    Keyword Args:
        seed: the world's seed. Defaults to ``None`` (fresh entropy).
        observation_dtype: ``torch.float32`` or ``torch.float64``. Defaults to
            ``torch.float32``.
        **kwargs: passed to ``PettingZooWrapper`` (e.g. ``device``).

    Examples:
        >>> from envs import make_env
        >>> env = MAACPettingZooWrapper(make_env("rover_tower"), seed=3)
        >>> td = env.reset()
        >>> td["rover", "observation"].shape, td["rover", "observation"].dtype
        (torch.Size([4, 13]), torch.float32)
        >>> env.set_seed(3)
        1003
    """

    def __init__(
        self,
        env: ScenarioParallelEnv,
        *,
        seed: Optional[int] = None,
        observation_dtype: torch.dtype = torch.float32,
        **kwargs,
    ):
        self._observation_dtype = _check_obs_dtype(observation_dtype)
        self._pending_seed = None
        group_map = kwargs.pop("group_map", None)
        if group_map is None and hasattr(env, "scenario"):
            group_map = {role: list(names) for role, names in env.scenario.groups.items()}
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=_PZ_VERSION_WARNING)
            super().__init__(
                env=env,
                seed=_check_seed(seed),
                group_map=group_map,
                categorical_actions=True,
                done_on_any=True,
                **kwargs,
            )

    def _make_specs(self, env) -> None:
        super()._make_specs(env)
        for group in self.group_map:
            spec = self.observation_spec[group, "observation"]
            if spec.dtype != self._observation_dtype:
                self.observation_spec[group, "observation"] = Unbounded(
                    shape=spec.shape, dtype=self._observation_dtype, device=self.device
                )

    def _init_env(self):
        # The stock wrapper resets once here (to learn the info keys); re-arm the seed so that
        # the user's first reset still starts the stream from it.
        super()._init_env()
        self._pending_seed = self.seed

    def _set_seed(self, seed: Optional[int]) -> None:
        self.seed = _check_seed(seed)
        self._pending_seed = self.seed

    def set_seed(self, seed: Optional[int] = None, static_seed: bool = False) -> Optional[int]:
        """Seeds the next reset with ``seed`` and returns the next world's seed, ``seed + 1000``.

        Args:
            seed: the seed. ``None`` leaves the stream as it is.
            static_seed: if ``True``, return ``seed`` itself (every world gets the same seed).
                Defaults to ``False``.

        Returns:
            The seed for the next world of a batch.
        """
        self._set_seed(seed)
        if seed is None or static_seed:
            return seed
        return int(seed) + SEED_STRIDE

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        streams = getattr(self._env, "_streams", None)
        self._pre_reset_rng = {
            "streams": None if streams is None else streams.state_dict(),
            "pending": self._pending_seed,
        }
        if self._pending_seed is not None and kwargs.get("seed") is None:
            kwargs["seed"] = self._pending_seed
        self._pending_seed = None
        return super()._reset(tensordict, **kwargs)

    def reset_rng_state(self) -> Optional[dict]:
        """The world's random state before its latest reset (``None`` before the first)."""
        return self.__dict__.get("_pre_reset_rng")

    def repeat_reset(self, state: dict) -> None:
        """Make the next reset repeat the one recorded in ``state`` (:meth:`reset_rng_state`)."""
        if state["streams"] is not None:
            if self._env._streams is None:
                self._env._streams = RandomStreams([None])
            self._env._streams.load_state_dict(state["streams"])
        self._pending_seed = state["pending"]


def _make_world(
    name: str,
    seed: Optional[int],
    observation_dtype: torch.dtype,
    device: str,
    env_kwargs: dict,
) -> MAACPettingZooWrapper:
    # Module-level (not a lambda) so that TorchRL's ParallelEnv can pickle it to its workers.
    return MAACPettingZooWrapper(
        make_env(name, **env_kwargs), seed=seed, observation_dtype=observation_dtype, device=device
    )


class VectorizedParticleEnv(EnvBase):
    """All worlds of a scenario in one TorchRL ``EnvBase``, stepped together by the batched core.

    Same specs, keys, seeding and trajectories as the ``"pettingzoo"`` backend of
    :func:`make_torchrl_env` (see the module docstring), at a fraction of the cost: a step is a
    few vectorized numpy operations over all worlds plus one ``TensorDict``. Partial resets via
    ``"_reset"`` (root or per group) reset only the selected worlds.

    Args:
        name: a registered scenario name (``envs.ENV_NAMES``: ``"rover_tower"``,
            ``"treasure_collection"``, ``"grouped_treasure_collection"``, ...).
        num_envs: number of worlds ``B`` (the batch size). Defaults to ``12``.

    Keyword Args:
        seed: batch seed; world ``k`` gets ``seed + 1000 * k``. Defaults to ``0``.
        device: where the tensors live (the simulation itself runs in numpy on the CPU).
            Defaults to ``"cpu"``.
        observation_dtype: ``torch.float32`` or ``torch.float64``. Defaults to
            ``torch.float32``.
        **env_kwargs: the PettingZoo env's constructor options (e.g. ``max_cycles``,
            ``n_collectors``, ``n_teams``), validated by ``envs.make_env``.

    Attributes:
        scenario: the batched scenario (stateless) that steps the worlds.
        group_map: role -> agent names.
        max_cycles: steps per episode.

    Examples:
        >>> env = VectorizedParticleEnv("treasure_collection", 4, seed=0)
        >>> td = env.rollout(3)
        >>> td["next", "collector", "reward"].shape
        torch.Size([4, 3, 6, 1])
    """

    def __init__(
        self,
        name: str,
        num_envs: int = 12,
        *,
        seed: Optional[int] = 0,
        device="cpu",
        observation_dtype: torch.dtype = torch.float32,
        **env_kwargs,
    ):
        name = _check_name(name)
        num_envs = _check_num_envs(num_envs)
        seed = _check_seed(seed)
        self._observation_dtype = _check_obs_dtype(observation_dtype)
        # One PettingZoo shell validates the options exactly as the other backend does and
        # yields the configured scenario; it is not stepped.
        shell = make_env(name, **env_kwargs)
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.name = name
        self.scenario = shell.scenario
        self.max_cycles = shell.max_cycles
        self.group_map = {role: list(names) for role, names in self.scenario.groups.items()}
        self._slices = self.scenario.group_slices
        self._n_actions = np.concatenate(
            [
                np.full(len(names), self.scenario.n_actions[role])
                for role, names in self.group_map.items()
            ]
        )
        self._make_specs()
        self._state = self.scenario.new_state(num_envs)
        self._streams = RandomStreams(world_seeds(seed, num_envs))
        self._t = np.zeros(num_envs, dtype=np.int64)
        self._pending: Optional[list[Optional[int]]] = None
        # Like the PettingZoo backend: a valid state from the start, and the seed re-armed so
        # that the first reset draws world k's stream from seed + 1000 k.
        self.scenario.reset_worlds(self._state, self._streams)
        self._pending = world_seeds(seed, num_envs) if seed is not None else None

    # ---- specs ---------------------------------------------------------------------------

    def _make_specs(self) -> None:
        dev = self.device
        obs, act, rew = Composite(device=dev), Composite(device=dev), Composite(device=dev)
        done = Composite(
            {
                k: Categorical(2, shape=(1,), dtype=torch.bool, device=dev)
                for k in ("done", "terminated", "truncated")
            },
            device=dev,
        )
        for role, names in self.group_map.items():
            n = len(names)
            obs[role] = Composite(
                observation=Unbounded(
                    (n, self.scenario.obs_dims[role]), dtype=self._observation_dtype, device=dev
                ),
                shape=(n,),
            )
            act[role] = Composite(
                action=Categorical(
                    self.scenario.n_actions[role], shape=(n,), dtype=torch.int64, device=dev
                ),
                shape=(n,),
            )
            rew[role] = Composite(
                reward=Unbounded((n, 1), dtype=torch.float32, device=dev), shape=(n,)
            )
            done[role] = Composite(
                {
                    k: Categorical(2, shape=(n, 1), dtype=torch.bool, device=dev)
                    for k in ("done", "terminated", "truncated")
                },
                shape=(n,),
            )
        self.full_observation_spec_unbatched = obs
        self.full_action_spec_unbatched = act
        self.full_reward_spec_unbatched = rew
        self.full_done_spec_unbatched = done

    # ---- seeding -------------------------------------------------------------------------

    def _set_seed(self, seed: Optional[int]) -> None:
        seed = _check_seed(seed)
        self._pending = None if seed is None else world_seeds(seed, self.batch_size[0])

    def set_seed(self, seed: Optional[int] = None, static_seed: bool = False) -> Optional[int]:
        """Seeds world ``k`` with ``seed + 1000 * k``, applied at that world's next reset.

        Args:
            seed: the batch seed. ``None`` leaves the streams as they are.
            static_seed: if ``True``, every world gets ``seed`` itself, and ``seed`` is
                returned. Defaults to ``False``.

        Returns:
            The seed a following batch would start from, ``seed + 1000 * num_envs`` (what
            ``SerialEnv``'s chain of :class:`MAACPettingZooWrapper` returns).
        """
        seed = _check_seed(seed)
        if seed is None:
            self._pending = None
            return None
        n = self.batch_size[0]
        if static_seed:
            self._pending = [seed] * n
            return seed
        self._set_seed(seed)
        return seed + SEED_STRIDE * n

    # ---- reset / step --------------------------------------------------------------------

    def _reset_mask(self, tensordict: TensorDictBase | None) -> np.ndarray:
        n = self.batch_size[0]
        if tensordict is None:
            return np.ones(n, dtype=bool)
        mask, found = torch.zeros(n, dtype=torch.bool), False
        for key in ["_reset"] + [(role, "_reset") for role in self.group_map]:
            r = tensordict.get(key, None)
            if r is not None:
                found = True
                mask |= r.reshape(n, -1).any(-1).cpu()
        return mask.numpy() if found else np.ones(n, dtype=bool)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        which = self._reset_mask(tensordict)
        # What the streams were before this reset drew: restoring it (env_rng_state /
        # set_env_rng_state) makes a rebuilt env redo this very reset, for exact resumes.
        self._pre_reset_rng = {
            "streams": self._streams.state_dict(),
            "pending": None if self._pending is None else list(self._pending),
        }
        if self._pending is not None and which.any():
            worlds = np.flatnonzero(which)
            seeds = [self._pending[w] for w in worlds]
            self._streams.reseed(seeds, worlds)
            left = [None if which[w] else s for w, s in enumerate(self._pending)]
            self._pending = left if any(s is not None for s in left) else None
        self.scenario.reset_worlds(self._state, self._streams, which)
        self._t[which] = 0
        return self._output(self.scenario.observe(self._state), None)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = torch.cat([tensordict.get((role, "action")) for role in self.group_map], dim=-1)
        actions = actions.cpu().numpy()
        if actions.min() < 0 or (actions >= self._n_actions).any():
            raise ValueError(
                f"actions out of range: each agent's action must be in 0..n_actions-1 "
                f"(n_actions per agent: {self._n_actions.tolist()})"
            )
        self._state, obs, rewards = self.scenario.step(
            self._state, actions.astype(np.int64, copy=False), self._streams
        )
        self._t += 1
        return self._output(obs, rewards)

    def _step_proc_data(self, next_tensordict_out: TensorDictBase) -> TensorDictBase:
        # EnvBase's version reshapes rewards and fills missing done keys by walking the specs,
        # a quarter of a 12-world step; _output already builds every key at its spec's shape.
        if self.run_type_checks:
            return super()._step_proc_data(next_tensordict_out)
        return next_tensordict_out

    def _output(self, obs: dict, rewards: Optional[np.ndarray]) -> TensorDict:
        n_worlds = self.batch_size[0]
        dev = self.device
        truncated = torch.from_numpy(self._t >= self.max_cycles).reshape(n_worlds, 1)
        terminated = torch.zeros_like(truncated)
        out = {}
        for role, names in self.group_map.items():
            n = len(names)
            group = {
                "observation": torch.from_numpy(obs[role]).to(self._observation_dtype, copy=True),
                # The flags are materialized (not expanded views): TorchRL writes into them.
                "done": truncated.unsqueeze(1).expand(n_worlds, n, 1).clone(),
                "terminated": terminated.unsqueeze(1).expand(n_worlds, n, 1).clone(),
                "truncated": truncated.unsqueeze(1).expand(n_worlds, n, 1).clone(),
            }
            if rewards is not None:
                group["reward"] = (
                    torch.from_numpy(rewards[:, self._slices[role]]).to(torch.float32).unsqueeze(-1)
                )
            out[role] = TensorDict(group, batch_size=(n_worlds, n))
        out["done"] = truncated.clone()
        out["terminated"] = terminated
        out["truncated"] = truncated
        td = TensorDict(out, batch_size=(n_worlds,))
        return td if dev is None or dev.type == "cpu" else td.to(dev, non_blocking=True)

    # ---- inspection ----------------------------------------------------------------------

    def world_state(self, world: int = 0) -> dict[str, np.ndarray]:
        """A copy of world ``world``'s state, in the layout of ``ParallelEnv.world_state()``
        (so ``envs.render.render_frame(env.name, env.world_state(k))`` draws it).

        Args:
            world: the world index. Defaults to ``0``.

        Returns:
            A dict of numpy arrays.

        Examples:
            >>> env = VectorizedParticleEnv("rover_tower", 2)
            >>> env.world_state(1)["tower_rover"].shape
            (4,)
        """
        n = self.batch_size[0]
        if not 0 <= int(world) < n:
            raise ValueError(f"world must be in 0..{n - 1}, got {world!r}")
        return self.scenario.get_world_state(self._state, int(world))

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(name={self.name!r}, num_envs={self.batch_size[0]}, "
            f"groups={ {r: len(a) for r, a in self.group_map.items()} }, device={self.device})"
        )


def make_torchrl_env(
    name: str,
    num_envs: int = 12,
    backend: str = "pettingzoo",
    seed: Optional[int] = 0,
    device="cpu",
    *,
    parallel: bool = False,
    workers: int = 1,
    mp_start_method: Optional[str] = None,
    observation_dtype: torch.dtype = torch.float32,
    **kwargs,
) -> EnvBase:
    """A batched TorchRL env of ``num_envs`` worlds of a registered scenario.

    One group per role (``rover``/``tower``, ``collector``/``deposit``); keys and specs are in
    the module docstring. Both backends give identical trajectories for the same seed and
    actions.

    Args:
        name: a registered scenario name (``envs.ENV_NAMES``: ``"rover_tower"``,
            ``"treasure_collection"``, ``"grouped_treasure_collection"``, or one added with
            ``envs.register_scenario``; under ``parallel=True`` with the ``"spawn"`` start
            method, the workers know only the scenarios that importing ``envs`` registers).
        num_envs: number of worlds (the batch size). Defaults to ``12``.
        backend: ``"pettingzoo"`` (PettingZooWrapper per world, batched by TorchRL) or
            ``"vectorized"`` (:class:`VectorizedParticleEnv`). Defaults to ``"pettingzoo"``.
        seed: batch seed; world ``k`` is seeded ``seed + 1000 * k``. Defaults to ``0``.
        device: device of the returned tensors. Defaults to ``"cpu"``.

    Keyword Args:
        parallel: ``"pettingzoo"`` backend only: one worker process per world, the same as
            ``workers=num_envs``. Defaults to ``False``.
        workers: ``"pettingzoo"`` backend only: worker processes stepping the worlds (TorchRL
            ``ParallelEnv``, ``num_envs / workers`` worlds each,
            :func:`envs.workers.batched_worlds`); ``1`` steps them all in this process
            (``SerialEnv``). Defaults to ``1``.
        mp_start_method: with worker processes, their multiprocessing start method
            (``"fork"`` starts in a fraction of the time of TorchRL's default, ``"spawn"``).
            Defaults to ``None`` (TorchRL's choice).
        observation_dtype: ``torch.float32`` or ``torch.float64``. Defaults to
            ``torch.float32``.
        **kwargs: the PettingZoo env's options, as for ``envs.make_env`` (``max_cycles``;
            ``n_collectors``, ``n_deposits``, ``n_treasures`` for CTC; ``n_teams`` for Grouped
            CTC).

    Returns:
        An ``EnvBase`` with batch size ``[num_envs]``.

    Raises:
        ValueError: unknown name or backend, bad ``num_envs``, seed or env option.

    Examples:
        >>> env = make_torchrl_env("rover_tower", num_envs=2, backend="vectorized", seed=0)
        >>> td = env.rollout(25)
        >>> nxt = td["next"]
        >>> nxt["tower", "truncated"][:, -1].all().item(), nxt["done"][:, :-1].any().item()
        (True, False)
    """
    name = _check_name(name)
    num_envs = _check_num_envs(num_envs)
    seed = _check_seed(seed)
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; valid backends are {list(BACKENDS)}")
    _check_obs_dtype(observation_dtype)
    if "render_mode" in kwargs and backend == "vectorized":
        raise ValueError(
            "render_mode is a PettingZoo option; render the vectorized backend with "
            "envs.render.render_frame(env.name, env.world_state(k))"
        )
    if backend == "vectorized":
        if parallel or workers != 1 or mp_start_method is not None:
            raise ValueError(
                "parallel, workers and mp_start_method apply to backend='pettingzoo' only"
            )
        return VectorizedParticleEnv(
            name, num_envs, seed=seed, device=device, observation_dtype=observation_dtype, **kwargs
        )
    # Validate the options once, here, with make_env's message, rather than in every worker.
    shell = make_env(name, **kwargs)
    if parallel:
        if workers not in (1, num_envs):
            raise ValueError(
                f"parallel=True runs one worker per world: workers={workers} contradicts it"
            )
        workers = num_envs
    workers = check_workers(workers, num_envs)
    if mp_start_method is not None and workers == 1:
        raise ValueError("mp_start_method needs worker processes (parallel=True or workers > 1)")
    env = batched_worlds(
        _make_world,
        [
            dict(
                name=name,
                seed=s,
                observation_dtype=observation_dtype,
                device=str(device),
                env_kwargs=dict(kwargs),
            )
            for s in world_seeds(seed, num_envs)
        ],
        workers=workers,
        device=device,
        mp_start_method=mp_start_method,
    )
    # The same descriptive attributes as VectorizedParticleEnv; set here because a batched
    # env would otherwise forward these look-ups to workers that have not started yet.
    env.name = name
    env.group_map = {role: list(names) for role, names in shell.scenario.groups.items()}
    env.max_cycles = shell.max_cycles
    return env


def _worlds(env: EnvBase) -> list:
    """The per-world envs (or the one vectorized env) under ``env``, through transforms."""
    base = env
    while isinstance(base, TransformedEnv):
        base = base.base_env
    # the vectorized env, one world, and batched envs that record their own pre-reset random
    # state (VMAS)
    if isinstance(base, VectorizedParticleEnv) or hasattr(type(base), "repeat_reset"):
        return [base]
    if isinstance(base, SerialEnv):
        if base.is_closed:
            base.start()  # an unstarted batched env has no worlds yet
        worlds = base.__dict__.get("_envs") or []
        if worlds and all(isinstance(w, MAACPettingZooWrapper) for w in worlds):
            return list(worlds)
    raise ValueError(
        f"random-stream state is available for VectorizedParticleEnv, VMAS (envs.vmas), for "
        f"SerialEnv of MAACPettingZooWrapper and for their worker processes "
        f"(envs.workers.batched_worlds), not for {type(base).__name__}"
    )


def env_rng_state(env: EnvBase) -> list:
    """The random streams of ``env`` as they were before its latest reset.

    With :func:`set_env_rng_state` on a freshly built env of the same configuration, the next
    reset repeats that latest reset exactly (same initial states, same streams afterwards):
    what a checkpoint taken at an episode boundary needs to resume exactly.

    Args:
        env: a :class:`VectorizedParticleEnv`, or a ``SerialEnv`` of
            :class:`MAACPettingZooWrapper` in this process or in worker processes (as
            :func:`make_torchrl_env` builds), possibly inside a ``TransformedEnv``.

    Returns:
        a picklable list, one entry per backend world object.

    Raises:
        ValueError: for another kind of env, or an env never reset.

    Examples:
        >>> env = make_torchrl_env("rover_tower", num_envs=2, backend="vectorized", seed=1)
        >>> first = env.reset()
        >>> state = env_rng_state(env)
        >>> again = make_torchrl_env("rover_tower", num_envs=2, backend="vectorized", seed=99)
        >>> set_env_rng_state(again, state)
        >>> bool((again.reset()["rover", "observation"] == first["rover", "observation"]).all())
        True
    """
    processes = workers_of(env)
    if processes is not None:
        worlds = world_rng_states(processes)
        if any(snap is None for snap in worlds):
            raise ValueError("the env has not been reset yet: there is no reset to repeat")
        return worlds
    out = []
    for world in _worlds(env):
        snap = getattr(world, "_pre_reset_rng", None)
        if snap is None:
            raise ValueError("the env has not been reset yet: there is no reset to repeat")
        out.append(snap)
    return out


def set_env_rng_state(env: EnvBase, state: list) -> None:
    """Make the next reset of ``env`` repeat the reset that :func:`env_rng_state` recorded."""
    processes = workers_of(env)
    if processes is not None:
        if len(state) != processes.batch_size.numel():
            raise ValueError(
                f"state holds {len(state)} worlds, the env has {processes.batch_size.numel()}"
            )
        repeat_world_resets(processes, state)
        return
    worlds = _worlds(env)
    if len(state) != len(worlds):
        raise ValueError(f"state holds {len(state)} worlds, the env has {len(worlds)}")
    for world, snap in zip(worlds, state):
        if hasattr(type(world), "repeat_reset"):
            world.repeat_reset(snap)
        else:  # the vectorized env
            world._streams.load_state_dict(snap["streams"])
            world._pending = None if snap["pending"] is None else list(snap["pending"])
