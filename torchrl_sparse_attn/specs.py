"""Group specs: the sizes and tensordict keys of each agent group, and reading them from an env.

The critic (:class:`AttentionCriticGroupSpec`) and the actor (:class:`MAACActorGroupSpec`) each
describe a group by its number of agents, observation size, number of actions (discrete) or
action dimensions (``continuous=True``) and the keys they read and write; keys left to ``None``
default to ``(group, leaf)``. :func:`group_specs_from_env` reads the sizes from any TorchRL
multi-agent env's specs (``Categorical``/``OneHot`` actions are discrete, ``Bounded`` ones
continuous), :func:`check_env` refuses in one line what MAAC cannot take (multi-discrete
actions, mixed kinds, a replay buffer larger than the machine's memory).
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Mapping, Sequence
from typing import ClassVar

import torch
from tensordict.utils import NestedKey
from torchrl.data import (
    Bounded,
    Categorical,
    Composite,
    MultiCategorical,
    MultiOneHot,
    OneHot,
)

__all__ = [
    "AttentionCriticGroupSpec",
    "MAACActorGroupSpec",
    "action_kind",
    "check_env",
    "env_group_map",
    "group_specs_from_env",
    "termination_key",
]


@dataclasses.dataclass
class _GroupSpec:
    """Sizes shared by every group spec, and the key defaults filled in by :meth:`resolve`."""

    # field name -> leaf of the default key (group, leaf); continuous groups' own leaves
    _DEFAULT_KEYS: ClassVar[dict[str, str]] = {}
    _CONTINUOUS_KEYS: ClassVar[dict[str, str]] = {}

    @property
    def observation_shape(self) -> tuple[int, ...]:
        """Each agent's observation before flattening (``obs_shape``), or ``(obs_dim,)``."""
        shape = getattr(self, "obs_shape", None)
        return tuple(int(d) for d in shape) if shape is not None else (int(self.obs_dim),)

    def resolve(self, group: str):
        """Returns a copy with every default key filled in for the group named ``group``.

        Raises:
            ValueError: a size (``n_agents``, ``obs_dim``, ``n_actions``) is below 1.
        """
        for field in ("n_agents", "obs_dim", "n_actions"):
            if int(getattr(self, field)) < 1:
                raise ValueError(f"group_specs[{group!r}].{field} must be >= 1")
        shape = getattr(self, "obs_shape", None)
        if shape is not None and math.prod(int(d) for d in shape) != int(self.obs_dim):
            raise ValueError(
                f"group_specs[{group!r}].obs_shape={tuple(shape)} holds "
                f"{math.prod(int(d) for d in shape)} values, not obs_dim={self.obs_dim}"
            )
        defaults = dict(self._DEFAULT_KEYS)
        if getattr(self, "continuous", False):
            defaults.update(self._CONTINUOUS_KEYS)
        filled = {k: (group, leaf) for k, leaf in defaults.items() if getattr(self, k) is None}
        return dataclasses.replace(self, **filled)


@dataclasses.dataclass
class AttentionCriticGroupSpec(_GroupSpec):
    """Sizes and tensordict keys of one agent group for the attention critic.

    Read by :class:`~torchrl_sparse_attn.critic.SparseAttentionCritic`.

    Keys left to ``None`` are filled in by the critic from the group name ``g``.

    Args:
        n_agents (int): number of agents in the group.
        obs_dim (int): size of each agent's (flat) observation.
        n_actions (int): number of discrete actions of each agent, or, with
            ``continuous=True``, the dimensions of its action vector.
        obs_key (NestedKey, optional): observations, ``[*B, n_agents, obs_dim]``.
            Defaults to ``(g, "observation")``.
        action_key (NestedKey, optional): actions, categorical ``[*B, n_agents]`` or one-hot
            ``[*B, n_agents, n_actions]``; continuous ``[*B, n_agents, n_actions]`` floats.
            Defaults to ``(g, "action")``.
        value_key (NestedKey, optional): where Q for every action is written,
            ``[*B, n_agents, n_actions]``, or, for a continuous group, ``Q_i(o, a)``
            ``[*B, n_agents, 1]``. Defaults to ``(g, "action_value")``, continuous
            ``(g, "state_action_value")``.
        attention_key (NestedKey, optional): where the attention weights are written when the
            critic returns them, ``[*B, n_agents, n_heads, N]``. Defaults to ``(g, "attention")``.
        attention_reg_key (NestedKey, optional): where the per-agent attention-logit
            regularizer is written when the critic returns attention, ``[*B, n_agents]``.
            Defaults to ``(g, "attention_reg")``.
        mask_key (NestedKey, optional): boolean ``[*B, n_agents]``, ``True`` for agents that are
            present. ``None`` (the default) means every agent is always present.
        continuous (bool): the agents' actions are real vectors of ``n_actions`` dimensions
            (the critic's action-input mode). Defaults to ``False``.
        obs_shape (tuple of int, optional): each agent's observation before it was flattened
            (e.g. ``(7, 7, 3)``), for an observation encoder. Defaults to ``(obs_dim,)``.

    Examples:
        >>> from torchrl_sparse_attn.specs import AttentionCriticGroupSpec
        >>> spec = AttentionCriticGroupSpec(n_agents=4, obs_dim=13, n_actions=5)
        >>> spec.resolve("rover").value_key
        ('rover', 'action_value')
        >>> AttentionCriticGroupSpec(3, 18, 2, continuous=True).resolve("agents").value_key
        ('agents', 'state_action_value')
    """

    n_agents: int
    obs_dim: int
    n_actions: int
    obs_key: NestedKey | None = None
    action_key: NestedKey | None = None
    value_key: NestedKey | None = None
    attention_key: NestedKey | None = None
    attention_reg_key: NestedKey | None = None
    mask_key: NestedKey | None = None
    continuous: bool = False
    obs_shape: tuple[int, ...] | None = None

    _DEFAULT_KEYS: ClassVar[dict[str, str]] = {
        "obs_key": "observation",
        "action_key": "action",
        "value_key": "action_value",
        "attention_key": "attention",
        "attention_reg_key": "attention_reg",
    }
    _CONTINUOUS_KEYS: ClassVar[dict[str, str]] = {"value_key": "state_action_value"}


@dataclasses.dataclass
class MAACActorGroupSpec(_GroupSpec):
    """Sizes and tensordict keys of one agent group for the MAAC policies.

    Read by :class:`~torchrl_sparse_attn.actor.MAACActor`.

    Keys left to ``None`` are filled in from the group name ``g``.

    Args:
        n_agents (int): number of agents in the group.
        obs_dim (int): size of each agent's (flat) observation.
        n_actions (int): number of discrete actions of each agent, or, with
            ``continuous=True``, the dimensions of its action vector.
        obs_key (NestedKey, optional): observations ``[*B, n_agents, obs_dim]``.
            Defaults to ``(g, "observation")``.
        action_key (NestedKey, optional): where the action is written. Defaults to
            ``(g, "action")``.
        logits_key (NestedKey, optional): where the logits ``[*B, n_agents, n_actions]`` are
            written; for a continuous group, where the tanh-Gaussian's pre-squash mean
            ``[*B, n_agents, n_actions]`` is written. Defaults to ``(g, "logits")``,
            continuous ``(g, "loc")``.
        log_prob_key (NestedKey, optional): where ``log π(a | o)`` ``[*B, n_agents]`` is
            written. Defaults to ``(g, "action_log_prob")``.
        one_hot (bool): write one-hot actions ``[*B, n_agents, n_actions]`` instead of
            int64 indices ``[*B, n_agents]``. Defaults to ``False``.
        continuous (bool): tanh-Gaussian policies over ``n_actions`` real dimensions, squashed
            into ``[action_low, action_high]``. Defaults to ``False``.
        action_low (float or Tensor): the lower bound of each action dimension, a number or a
            tensor broadcastable to ``[n_agents, n_actions]``. Defaults to ``-1.0``.
        action_high (float or Tensor): the upper bound, as ``action_low``. Defaults to ``1.0``.
        scale_key (NestedKey, optional): continuous groups: where the tanh-Gaussian's standard
            deviation ``[*B, n_agents, n_actions]`` is written. Defaults to ``(g, "scale")``.
        obs_shape (tuple of int, optional): each agent's observation before it was flattened,
            for an observation encoder. Defaults to ``(obs_dim,)``.

    Examples:
        >>> from torchrl_sparse_attn.specs import MAACActorGroupSpec
        >>> MAACActorGroupSpec(n_agents=2, obs_dim=84, n_actions=5).resolve("deposit").logits_key
        ('deposit', 'logits')
        >>> spec = MAACActorGroupSpec(3, 18, 2, continuous=True, action_low=0.0).resolve("agents")
        >>> spec.logits_key, spec.action_spec().shape, spec.bounds()[0].max().item()
        (('agents', 'loc'), torch.Size([3, 2]), 0.0)
    """

    n_agents: int
    obs_dim: int
    n_actions: int
    obs_key: NestedKey | None = None
    action_key: NestedKey | None = None
    logits_key: NestedKey | None = None
    log_prob_key: NestedKey | None = None
    one_hot: bool = False
    continuous: bool = False
    action_low: float | torch.Tensor = -1.0
    action_high: float | torch.Tensor = 1.0
    scale_key: NestedKey | None = None
    obs_shape: tuple[int, ...] | None = None

    _DEFAULT_KEYS: ClassVar[dict[str, str]] = {
        "obs_key": "observation",
        "action_key": "action",
        "logits_key": "logits",
        "log_prob_key": "action_log_prob",
        "scale_key": "scale",
    }
    _CONTINUOUS_KEYS: ClassVar[dict[str, str]] = {"logits_key": "loc"}

    def bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(low, high)``, each ``[n_agents, n_actions]`` float32, of a continuous group.

        Raises:
            ValueError: a bound is not finite, ``low >= high`` somewhere, or the shapes do not
                broadcast to ``[n_agents, n_actions]``.
        """
        shape = (self.n_agents, self.n_actions)
        try:
            low = torch.as_tensor(self.action_low, dtype=torch.float32).expand(shape).clone()
            high = torch.as_tensor(self.action_high, dtype=torch.float32).expand(shape).clone()
        except RuntimeError as err:
            raise ValueError(
                f"action bounds do not broadcast to [n_agents, n_actions] = {list(shape)}: {err}"
            ) from None
        if not (torch.isfinite(low).all() and torch.isfinite(high).all() and (high > low).all()):
            raise ValueError(
                f"action bounds must be finite with low < high, got low={low.tolist()}, "
                f"high={high.tolist()}"
            )
        return low, high

    def action_spec(self) -> Categorical | OneHot | Bounded:
        """The TorchRL spec of one group's action, per the ``one_hot`` layout (or ``Bounded``)."""
        if self.continuous:
            low, high = self.bounds()
            return Bounded(low, high, shape=(self.n_agents, self.n_actions), dtype=torch.float32)
        if self.one_hot:
            return OneHot(self.n_actions, shape=(self.n_agents, self.n_actions), dtype=torch.int64)
        return Categorical(self.n_actions, shape=(self.n_agents,), dtype=torch.int64)


def action_kind(spec, group: str) -> tuple[str, int]:
    """``("discrete", n_actions)`` or ``("continuous", action_dims)`` of a group's action spec.

    Raises:
        ValueError: a multi-discrete spec (``MultiCategorical``/``MultiOneHot``, gymnasium's
            ``MultiDiscrete``), or anything else that is neither discrete nor bounded real.

    Examples:
        >>> from torchrl.data import Bounded, Categorical
        >>> action_kind(Categorical(5, shape=(3,)), "agents")
        ('discrete', 5)
        >>> action_kind(Bounded(-1.0, 1.0, shape=(3, 2)), "agents")
        ('continuous', 2)
    """
    if isinstance(spec, (MultiCategorical, MultiOneHot)):
        raise ValueError(
            f"Group {group!r}: {type(spec).__name__} actions (a MultiDiscrete space) are not "
            "supported: MAAC takes one Discrete or one Box action per agent"
        )
    if isinstance(spec, OneHot):
        return "discrete", int(spec.shape[-1])
    if isinstance(spec, Categorical):
        return "discrete", int(spec.space.n)
    if isinstance(spec, Bounded) and spec.dtype.is_floating_point and len(spec.shape) == 2:
        low, high = spec.space.low, spec.space.high
        if not (torch.isfinite(low).all() and torch.isfinite(high).all() and (high > low).all()):
            raise ValueError(
                f"Group {group!r}: continuous actions need finite bounds with low < high, got "
                f"low={low.tolist()}, high={high.tolist()}"
            )
        return "continuous", int(spec.shape[-1])
    raise ValueError(
        f"Group {group!r}: the action spec must be Categorical or OneHot (discrete actions) or "
        f"Bounded [n_agents, dims] floats (continuous actions), got {type(spec).__name__} of "
        f"shape {tuple(spec.shape)}"
    )


def _n_actions_from_spec(spec, group: str) -> int:
    return action_kind(spec, group)[1]


def flattened_observation_shapes(env) -> dict[NestedKey, tuple[int, ...]]:
    """Observation key -> each agent's shape before flattening, from the env's
    :class:`~torchrl_sparse_attn.transforms.FlattenAgentObservations` transforms (if any)."""
    from torchrl.envs import Compose, TransformedEnv

    from .transforms import FlattenAgentObservations

    shapes: dict[NestedKey, tuple[int, ...]] = {}
    while isinstance(env, TransformedEnv):  # (a batched env's getattr would ask its workers)
        transform = env.transform
        for t in transform.transforms if isinstance(transform, Compose) else [transform]:
            if isinstance(t, FlattenAgentObservations):
                shapes.update(t.shapes)
        env = env.base_env
    return shapes


def env_group_map(env) -> dict[str, list[str]]:
    """Group name -> agent names of a TorchRL multi-agent env, batched ones included.

    Read from ``env.group_map`` where the env has one. A ``SerialEnv``/``ParallelEnv`` of
    PettingZoo wrappers has none of its own (before ``start()`` asking raises inside TorchRL,
    after it the workers' maps come back as a list): then the workers' map, or, failing
    that, the groups of the action spec (each a composite with one agent dimension).

    Examples:
        >>> from torchrl.envs import SerialEnv
        >>> from torchrl_sparse_attn.testing import make_random_teams_env
        >>> env_group_map(SerialEnv(2, make_random_teams_env))
        {'scout': ['scout_0', 'scout_1'], 'base': ['base_0']}
    """
    try:
        group_map = env.group_map
    except (AttributeError, RecursionError, RuntimeError):  # a batched env not started
        group_map = None
    if isinstance(group_map, Sequence) and group_map and isinstance(group_map[0], Mapping):
        group_map = group_map[0]  # the workers' maps of a started batched env, all alike
    if isinstance(group_map, Mapping) and group_map:
        return {g: list(agents) for g, agents in group_map.items()}
    try:
        actions = env.full_action_spec_unbatched
    except AttributeError:
        actions = None
    out = {}
    for key, spec in actions.items() if actions is not None else ():
        if isinstance(spec, Composite) and len(spec.shape) == 1:
            out[key] = [f"{key}_{i}" for i in range(spec.shape[0])]
    if not out:
        raise ValueError(
            f"{type(env).__name__} has no agent groups: expected a TorchRL multi-agent env "
            "(a group_map, or per-group composite action specs with an agent dimension)"
        )
    return out


def group_specs_from_env(
    env,
    *,
    groups: Sequence[str] | None = None,
    obs_key: str = "observation",
    action_key: str = "action",
    mask_key: str | None = "mask",
) -> dict[str, AttentionCriticGroupSpec]:
    """Reads each group's sizes and keys from a TorchRL multi-agent env.

    Args:
        env (EnvBase): a TorchRL env with a ``group_map``.

    Keyword Args:
        groups (sequence of str, optional): a subset (and order) of the env's groups.
            Defaults to all, in ``group_map`` order.
        obs_key (str): the observation entry inside each group. Defaults to ``"observation"``.
        action_key (str): the action entry inside each group. Defaults to ``"action"``.
        mask_key (str, optional): the mask entry inside each group, used when the env has one.
            Defaults to ``"mask"``.

    Returns:
        dict[str, AttentionCriticGroupSpec]: one resolved spec per group.

    Examples:
        >>> from torchrl_sparse_attn.testing import make_random_teams_env
        >>> specs = group_specs_from_env(make_random_teams_env())
        >>> {g: (s.n_agents, s.obs_dim, s.n_actions) for g, s in specs.items()}
        {'scout': (2, 6, 4), 'base': (1, 3, 2)}
    """
    group_map = env_group_map(env)
    if groups is None:
        groups = list(group_map)
    unknown = [g for g in groups if g not in group_map]
    if unknown:
        raise ValueError(f"Unknown group(s) {unknown}; the env's groups are {list(group_map)}")
    obs_specs = env.full_observation_spec_unbatched
    action_specs = env.full_action_spec_unbatched
    shapes = flattened_observation_shapes(env)
    specs, kinds = {}, {}
    for g in groups:
        n_agents = len(group_map[g])
        if (g, obs_key) not in obs_specs.keys(include_nested=True):
            raise ValueError(f"Group {g!r}: the env has no observation entry {(g, obs_key)}")
        obs_spec = obs_specs[g, obs_key]
        if len(obs_spec.shape) > 2 and obs_spec.shape[0] == n_agents:
            raise ValueError(
                f"Group {g!r}: observations of shape {tuple(obs_spec.shape[1:])} per agent: "
                "flatten them for the networks with TransformedEnv(env, "
                "torchrl_sparse_attn.transforms.FlattenAgentObservations.from_env(env))"
            )
        if len(obs_spec.shape) != 2 or obs_spec.shape[0] != n_agents:
            raise ValueError(
                f"Group {g!r}: expected a flat observation spec [n_agents={n_agents}, obs_dim], "
                f"got {tuple(obs_spec.shape)} (the agents of one group must share their "
                "observation size: group them by role)"
            )
        if (g, action_key) not in action_specs.keys(include_nested=True):
            raise ValueError(f"Group {g!r}: the env has no action entry {(g, action_key)}")
        kind, n_actions = action_kind(action_specs[g, action_key], g)
        kinds[g] = kind
        has_mask = mask_key is not None and (g, mask_key) in obs_specs.keys(include_nested=True)
        shape = shapes.get((g, obs_key))
        specs[g] = AttentionCriticGroupSpec(
            n_agents=n_agents,
            obs_dim=int(obs_spec.shape[-1]),
            n_actions=n_actions,
            obs_key=(g, obs_key),
            action_key=(g, action_key),
            mask_key=(g, mask_key) if has_mask else None,
            continuous=kind == "continuous",
            obs_shape=shape,
        ).resolve(g)
    if len(set(kinds.values())) > 1:
        by_kind = {k: [g for g, v in kinds.items() if v == k] for k in sorted(set(kinds.values()))}
        raise ValueError(
            f"the env's groups mix action kinds ({by_kind}): MAAC trains one kind per env, "
            "all discrete or all continuous"
        )
    return specs


def _memory_bytes() -> int | None:
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, OSError, ValueError):
        return None


def _fmt_bytes(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB", "PB"):
        if n < 1000 or unit == "PB":
            return f"{n:.3g} {unit}"
        n /= 1000
    return f"{n:.3g} PB"  # pragma: no cover


def check_env(
    env,
    *,
    buffer_size: int | None = None,
    memory_bytes: int | None = None,
    groups: Sequence[str] | None = None,
) -> dict[str, AttentionCriticGroupSpec]:
    """Reads the env's group specs and refuses, in one line, what MAAC cannot train on.

    Besides :func:`group_specs_from_env`'s refusals (multi-discrete actions, mixed action
    kinds, unflattened observations), a replay buffer of ``buffer_size`` transitions whose
    observations (each transition keeps the observation and the next one) would not fit in
    ``memory_bytes``.

    Keyword Args:
        buffer_size (int, optional): the replay buffer's capacity; ``None`` skips the check.
        memory_bytes (int, optional): the memory the buffer may take. Defaults to the machine's
            physical memory.
        groups (sequence of str, optional): the groups trained. Defaults to all.

    Returns:
        dict[str, AttentionCriticGroupSpec]: the group specs.

    Raises:
        ValueError: one line naming the group, the space or the bytes, and the remedy.

    Examples:
        >>> from torchrl_sparse_attn.testing import make_random_teams_env
        >>> sorted(check_env(make_random_teams_env(), buffer_size=10**6))
        ['base', 'scout']
        >>> check_env(make_random_teams_env(), buffer_size=10**6, memory_bytes=10**6)
        ... # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: a replay buffer of 1000000 transitions needs 120 MB for its observations ...
    """
    specs = group_specs_from_env(env, groups=groups)
    if buffer_size is None:
        return specs
    obs_specs = env.full_observation_spec_unbatched
    per_transition = 0
    parts = []
    for g, spec in specs.items():
        dtype = obs_specs[spec.obs_key].dtype
        size = torch.empty((), dtype=dtype).element_size()
        nbytes = 2 * spec.n_agents * spec.obs_dim * size  # the observation and the next one
        per_transition += nbytes
        parts.append(f"{g}: 2 x {spec.n_agents} x {spec.obs_dim} x {size} B")
    need = per_transition * int(buffer_size)
    limit = _memory_bytes() if memory_bytes is None else int(memory_bytes)
    if limit is not None and need > limit:
        raise ValueError(
            f"a replay buffer of {int(buffer_size)} transitions needs {_fmt_bytes(need)} for its "
            f"observations ({_fmt_bytes(per_transition)} a transition: {'; '.join(parts)}), more "
            f"than the {_fmt_bytes(limit)} of memory here: lower algo.buffer_size (at most "
            f"{max(1, limit // max(per_transition, 1))}), or preprocess the observation into a "
            "smaller one in the env (and encode it with algo.obs_encoder)"
        )
    return specs


def termination_key(env, groups: Sequence[str] | None = None) -> NestedKey:
    """The ``terminated`` key of :class:`~torchrl_sparse_attn.loss.MAACLoss` for ``env``.

    In order of preference: the ``"episode_terminated"`` flag of
    :class:`~torchrl_sparse_attn.transforms.SynchronousEpisodes` (envs whose worlds terminate
    early, VMAS), each group's own ``(group, "terminated")`` (PettingZoo, the paper's envs; the
    loss's default, returned as its ``"{group}"`` template), the root ``"terminated"`` shared
    by all agents of a world.

    Raises:
        ValueError: the env has none of them.

    Examples:
        >>> from torchrl_sparse_attn.testing import make_random_teams_env
        >>> termination_key(make_random_teams_env())
        ('{group}', 'terminated')
    """
    from .transforms import EPISODE_TERMINATED

    if EPISODE_TERMINATED in env.full_observation_spec.keys():
        return EPISODE_TERMINATED
    done_keys = set(env.full_done_spec.keys(True, True))
    groups = list(env_group_map(env)) if groups is None else list(groups)
    if all((g, "terminated") in done_keys for g in groups):
        return ("{group}", "terminated")
    if "terminated" in done_keys:
        return "terminated"
    raise ValueError(
        f"the env has no termination entry for groups {groups}: expected (group, 'terminated') "
        f"or a root 'terminated' in its done spec, which holds {sorted(map(str, done_keys))}"
    )
