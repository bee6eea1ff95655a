"""Group specs: the sizes and tensordict keys of each agent group, and reading them from an env.

The critic (:class:`AttentionCriticGroupSpec`) and the actor (:class:`MAACActorGroupSpec`) each
describe a group by its number of agents, observation size, number of actions and the keys
they read and write; keys left to ``None`` default to ``(group, leaf)``.
:func:`group_specs_from_env` reads the sizes from any TorchRL multi-agent env's specs.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import ClassVar

import torch
from tensordict.utils import NestedKey
from torchrl.data import Categorical, Composite, OneHot

__all__ = [
    "AttentionCriticGroupSpec",
    "MAACActorGroupSpec",
    "env_group_map",
    "group_specs_from_env",
    "termination_key",
]


@dataclasses.dataclass
class _GroupSpec:
    """Sizes shared by every group spec, and the key defaults filled in by :meth:`resolve`."""

    # field name -> leaf of the default key (group, leaf)
    _DEFAULT_KEYS: ClassVar[dict[str, str]] = {}

    def resolve(self, group: str):
        """Returns a copy with every default key filled in for the group named ``group``.

        Raises:
            ValueError: a size (``n_agents``, ``obs_dim``, ``n_actions``) is below 1.
        """
        for field in ("n_agents", "obs_dim", "n_actions"):
            if int(getattr(self, field)) < 1:
                raise ValueError(f"group_specs[{group!r}].{field} must be >= 1")
        filled = {
            k: (group, leaf) for k, leaf in self._DEFAULT_KEYS.items() if getattr(self, k) is None
        }
        return dataclasses.replace(self, **filled)


@dataclasses.dataclass
class AttentionCriticGroupSpec(_GroupSpec):
    """Sizes and tensordict keys of one agent group for the attention critic.

    Read by :class:`~torchrl_sparse_attn.critic.SparseAttentionCritic`.

    Keys left to ``None`` are filled in by the critic from the group name ``g``.

    Args:
        n_agents (int): number of agents in the group.
        obs_dim (int): size of each agent's (flat) observation.
        n_actions (int): number of discrete actions of each agent.
        obs_key (NestedKey, optional): observations, ``[*B, n_agents, obs_dim]``.
            Defaults to ``(g, "observation")``.
        action_key (NestedKey, optional): actions, categorical ``[*B, n_agents]`` or one-hot
            ``[*B, n_agents, n_actions]``. Defaults to ``(g, "action")``.
        value_key (NestedKey, optional): where Q for every action is written,
            ``[*B, n_agents, n_actions]``. Defaults to ``(g, "action_value")``.
        attention_key (NestedKey, optional): where the attention weights are written when the
            critic returns them, ``[*B, n_agents, n_heads, N]``. Defaults to ``(g, "attention")``.
        attention_reg_key (NestedKey, optional): where the per-agent attention-logit
            regularizer is written when the critic returns attention, ``[*B, n_agents]``.
            Defaults to ``(g, "attention_reg")``.
        mask_key (NestedKey, optional): boolean ``[*B, n_agents]``, ``True`` for agents that are
            present. ``None`` (the default) means every agent is always present.

    Examples:
        >>> from torchrl_sparse_attn.specs import AttentionCriticGroupSpec
        >>> spec = AttentionCriticGroupSpec(n_agents=4, obs_dim=13, n_actions=5)
        >>> spec.resolve("rover").value_key
        ('rover', 'action_value')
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

    _DEFAULT_KEYS: ClassVar[dict[str, str]] = {
        "obs_key": "observation",
        "action_key": "action",
        "value_key": "action_value",
        "attention_key": "attention",
        "attention_reg_key": "attention_reg",
    }


@dataclasses.dataclass
class MAACActorGroupSpec(_GroupSpec):
    """Sizes and tensordict keys of one agent group for the MAAC policies.

    Read by :class:`~torchrl_sparse_attn.actor.MAACActor`.

    Keys left to ``None`` are filled in from the group name ``g``.

    Args:
        n_agents (int): number of agents in the group.
        obs_dim (int): size of each agent's (flat) observation.
        n_actions (int): number of discrete actions of each agent.
        obs_key (NestedKey, optional): observations ``[*B, n_agents, obs_dim]``.
            Defaults to ``(g, "observation")``.
        action_key (NestedKey, optional): where the action is written. Defaults to
            ``(g, "action")``.
        logits_key (NestedKey, optional): where the logits ``[*B, n_agents, n_actions]`` are
            written. Defaults to ``(g, "logits")``.
        log_prob_key (NestedKey, optional): where ``log π(a | o)`` ``[*B, n_agents]`` is
            written. Defaults to ``(g, "action_log_prob")``.
        one_hot (bool): write one-hot actions ``[*B, n_agents, n_actions]`` instead of
            int64 indices ``[*B, n_agents]``. Defaults to ``False``.

    Examples:
        >>> from torchrl_sparse_attn.specs import MAACActorGroupSpec
        >>> MAACActorGroupSpec(n_agents=2, obs_dim=84, n_actions=5).resolve("deposit").logits_key
        ('deposit', 'logits')
    """

    n_agents: int
    obs_dim: int
    n_actions: int
    obs_key: NestedKey | None = None
    action_key: NestedKey | None = None
    logits_key: NestedKey | None = None
    log_prob_key: NestedKey | None = None
    one_hot: bool = False

    _DEFAULT_KEYS: ClassVar[dict[str, str]] = {
        "obs_key": "observation",
        "action_key": "action",
        "logits_key": "logits",
        "log_prob_key": "action_log_prob",
    }

    def action_spec(self) -> Categorical | OneHot:
        """The TorchRL spec of one group's action, per the ``one_hot`` layout."""
        if self.one_hot:
            return OneHot(self.n_actions, shape=(self.n_agents, self.n_actions), dtype=torch.int64)
        return Categorical(self.n_actions, shape=(self.n_agents,), dtype=torch.int64)


def _n_actions_from_spec(spec, group: str) -> int:
    if isinstance(spec, OneHot):
        return int(spec.shape[-1])
    if isinstance(spec, Categorical):
        return int(spec.space.n)
    raise ValueError(
        f"Group {group!r}: the action spec must be Categorical or OneHot (discrete actions), "
        f"got {type(spec).__name__}"
    )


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
    specs = {}
    for g in groups:
        n_agents = len(group_map[g])
        if (g, obs_key) not in obs_specs.keys(include_nested=True):
            raise ValueError(f"Group {g!r}: the env has no observation entry {(g, obs_key)}")
        obs_spec = obs_specs[g, obs_key]
        if len(obs_spec.shape) != 2 or obs_spec.shape[0] != n_agents:
            raise ValueError(
                f"Group {g!r}: expected a flat observation spec [n_agents={n_agents}, obs_dim], "
                f"got {tuple(obs_spec.shape)} (the agents of one group must share their "
                "observation size: group them by role)"
            )
        if (g, action_key) not in action_specs.keys(include_nested=True):
            raise ValueError(f"Group {g!r}: the env has no action entry {(g, action_key)}")
        n_actions = _n_actions_from_spec(action_specs[g, action_key], g)
        has_mask = mask_key is not None and (g, mask_key) in obs_specs.keys(include_nested=True)
        specs[g] = AttentionCriticGroupSpec(
            n_agents=n_agents,
            obs_dim=int(obs_spec.shape[-1]),
            n_actions=n_actions,
            obs_key=(g, obs_key),
            action_key=(g, action_key),
            mask_key=(g, mask_key) if has_mask else None,
        ).resolve(g)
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
