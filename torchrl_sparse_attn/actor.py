"""MAAC's decentralized policies, one TorchRL actor for all agent groups.

Discrete groups get MAAC's categorical policies; continuous groups (``Box`` actions) the same
network with a tanh-Gaussian head, squashed into each group's own action bounds.

References:
    - Iqbal, S. and Sha, F. *Actor-Attention-Critic for Multi-Agent Reinforcement Learning.*
      ICML 2019. https://arxiv.org/abs/1810.02912
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torch.distributions import Categorical
from torch.nn import functional as F
from torchrl.data import OneHot
from torchrl.envs import EnvBase
from torchrl.modules import OneHotCategorical, ProbabilisticActor, TanhNormal

from torchrl_sparse_attn.layers import (
    StackedLinear,
    encode_observations,
    encoder_features,
    make_input_norm,
    per_group_flags,
)
from torchrl_sparse_attn.specs import (
    AttentionCriticGroupSpec,
    MAACActorGroupSpec,
    group_specs_from_env,
)

__all__ = ["LOG_STD_MAX", "LOG_STD_MIN", "MAACActor", "MAACActorGroupSpec", "make_maac_actor"]

#: the range of a tanh-Gaussian policy's log standard deviation (a smooth squash into it)
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


def squashed_log_std(raw: torch.Tensor) -> torch.Tensor:
    """The network's raw output mapped smoothly into ``[LOG_STD_MIN, LOG_STD_MAX]``."""
    return LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(raw) + 1.0)


class _MAACPolicyNet(nn.Module):
    """MAAC's policy network for every agent of one group, batched over the agents.

    Per agent, ``BN(o_i) → Linear(·, h) → LeakyReLU → Linear(h, h) → LeakyReLU
    → Linear(h, |A|)``.

    Maps ``[*B, n_agents, obs_dim]`` to logits ``[*B, n_agents, n_actions]`` with one batched
    matmul per layer over the agents (or one GEMM when the parameters are shared, in which case
    the agent's one-hot index is appended to its normalized observation).
    """

    def __init__(
        self,
        n_agents: int,
        obs_dim: int,
        n_actions: int,
        *,
        hidden_dim: int,
        shared: bool,
        input_norm: bool,
        negative_slope: float,
        norm_kwargs: dict,
        device: torch.device | str | None,
        continuous: bool = False,
        encoder: nn.Module | None = None,
        group: str = "",
    ) -> None:
        super().__init__()
        self.n_agents = n_agents
        self.obs_dim = obs_dim
        self.n_actions = n_actions
        self.shared = shared
        self.negative_slope = negative_slope
        self.continuous = bool(continuous)
        self.encoder = encoder.to(device) if encoder is not None else None
        features = encoder_features(encoder, obs_dim, group)
        id_dim = n_agents if shared else 0
        self.norm = make_input_norm(input_norm, n_agents, features, device=device, **norm_kwargs)
        self.fc1 = StackedLinear(
            n_agents, features + id_dim, hidden_dim, shared=shared, agent_id=shared, device=device
        )
        self.fc2 = StackedLinear(n_agents, hidden_dim, hidden_dim, shared=shared, device=device)
        out = 2 * n_actions if self.continuous else n_actions  # (loc, log std) per dimension
        self.fc3 = StackedLinear(n_agents, hidden_dim, out, shared=shared, device=device)

    def forward(self, obs: torch.Tensor) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        n, d = self.n_agents, self.obs_dim
        if obs.ndim < 2 or tuple(obs.shape[-2:]) != (n, d):
            raise ValueError(
                f"Expected observations of shape [*B, {n}, {d}], got {tuple(obs.shape)}"
            )
        lead = obs.shape[:-2]
        x = encode_observations(self.encoder, obs.reshape(-1, n, d).transpose(0, 1))
        x = self.norm(x)  # agent-major [n, M, features]; a shared fc1 appends the agent index
        # In place: a matmul's backward does not need its output, only the activation does.
        x = F.leaky_relu_(self.fc1(x), self.negative_slope)
        x = F.leaky_relu_(self.fc2(x), self.negative_slope)
        out = self.fc3(x).transpose(0, 1)
        if not self.continuous:
            return out.reshape(*lead, n, self.n_actions)
        loc, raw = out.reshape(*lead, n, 2 * self.n_actions).chunk(2, dim=-1)
        return loc, squashed_log_std(raw).exp()


def _as_actor_spec(name: str, spec) -> MAACActorGroupSpec:
    if isinstance(spec, MAACActorGroupSpec):
        return spec.resolve(name)
    if isinstance(spec, AttentionCriticGroupSpec):
        # Reuse the critic's layout so that one set of group specs can build both modules
        # (a continuous group's bounds are then [-1, 1]).
        return MAACActorGroupSpec(
            n_agents=spec.n_agents,
            obs_dim=spec.obs_dim,
            n_actions=spec.n_actions,
            obs_key=spec.obs_key,
            action_key=spec.action_key,
            continuous=spec.continuous,
            obs_shape=spec.obs_shape,
        ).resolve(name)
    raise TypeError(
        f"group_specs[{name!r}] must be a MAACActorGroupSpec or an AttentionCriticGroupSpec, "
        f"got {type(spec).__name__}"
    )


class MAACActor(TensorDictSequential):
    """MAAC's discrete policies for every agent group, as one TorchRL actor.

    One :class:`~torchrl.modules.ProbabilisticActor` per group, run in sequence. Each agent's
    policy is
    ``BN(o_i) → Linear(·, h) → LeakyReLU → Linear(h, h) → LeakyReLU → Linear(h, |A_i|)``
    (``BN`` = ``BatchNorm1d(affine=False)``, per agent), with its own parameters or, with
    ``share_params``, shared by the agents of its group (then fed the agent's one-hot index).
    The logits parametrize a categorical distribution: actions are sampled under
    ``ExplorationType.RANDOM`` (collectors set it) and are the argmax under
    ``ExplorationType.DETERMINISTIC`` (and when no exploration type is set, TorchRL's default
    for probabilistic actors).

    A continuous group (``continuous=True``) has the same network with ``2·dims`` outputs, the
    mean ``μ`` and (smoothly bounded) log standard deviation of a Gaussian, and acts with
    TorchRL's ``TanhNormal``: ``a = low + (high - low)·(tanh(u) + 1)/2``, ``u ~ N(μ, σ)``, in the
    group's own bounds (MPE2's ``[0, 1]``, VMAS's ``[-u_range, u_range]``); the deterministic
    action is ``tanh(μ)`` so squashed. It writes ``loc`` (``μ``) and ``scale`` (``σ``) instead of
    logits.

    Args:
        group_specs (Mapping[str, MAACActorGroupSpec | AttentionCriticGroupSpec]): group name ->
            sizes and keys.

    Keyword Args:
        hidden_dim (int): width of both hidden layers. Defaults to ``128``.
        share_params (bool or Mapping[str, bool]): share each group's network across its agents
            (all groups, or per group name). Defaults to ``False``.
        input_norm (bool): MAAC's input ``BatchNorm1d(affine=False)``. Defaults to ``True``.
        negative_slope (float): slope of the LeakyReLUs. Defaults to ``0.01``.
        norm_momentum (float): momentum of the running statistics. Defaults to ``0.1``.
        norm_track_running_stats (bool): keep running statistics for eval mode; ``False``
            always uses batch statistics. Defaults to ``True``.
        action_specs (Mapping[str, TensorSpec], optional): per group, the env's action spec,
            used instead of one built from the group spec. Defaults to ``None``.
        obs_encoders (Mapping[str, nn.Module], optional): group -> observation encoder run on
            each agent's observation before the input norm (``[M, obs_dim]`` to
            ``[M, out_features]``, e.g. :class:`~torchrl_sparse_attn.encoders.ConvEncoder`).
            Defaults to ``None``.
        device (torch.device, optional): where the parameters are created. Defaults to ``None``.

    Keys:
        Reads ``obs_key``; writes ``logits_key`` ``[*B, n_g, A_g]``, ``action_key`` (int64
        ``[*B, n_g]``, or one-hot ``[*B, n_g, A_g]`` with ``one_hot=True``) and
        ``log_prob_key`` ``[*B, n_g]``, for every group ``g``; a continuous group writes
        ``logits_key`` (``loc``) and ``scale_key``, ``[*B, n_g, dims]`` each, and a float
        ``action_key`` ``[*B, n_g, dims]``.

    .. note::
        In train mode the input normalization uses the statistics of the batch it is given
        (one sample falls back to the running statistics). MAAC collects experience with its
        policies in eval mode, so call ``actor.eval()`` before collecting and ``actor.train()``
        before the policy update to reproduce it.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> from torchrl_sparse_attn.actor import MAACActor, MAACActorGroupSpec
        >>> actor = MAACActor({
        ...     "collector": MAACActorGroupSpec(n_agents=6, obs_dim=86, n_actions=5),
        ...     "deposit": MAACActorGroupSpec(n_agents=2, obs_dim=84, n_actions=5),
        ... })
        >>> td = TensorDict({"collector": {"observation": torch.randn(10, 6, 86)},
        ...                  "deposit": {"observation": torch.randn(10, 2, 84)}}, batch_size=[10])
        >>> with set_exploration_type(ExplorationType.RANDOM):
        ...     td = actor(td)
        >>> td["collector", "action"].shape, td["collector", "action"].dtype
        (torch.Size([10, 6]), torch.int64)
        >>> td["deposit", "logits"].shape, td["deposit", "action_log_prob"].shape
        (torch.Size([10, 2, 5]), torch.Size([10, 2]))

        Continuous actions in ``[0, 1]`` (MPE2's bounds):

        >>> cont = MAACActor({"agent": MAACActorGroupSpec(3, 18, 5, continuous=True,
        ...                                               action_low=0.0, action_high=1.0)})
        >>> td = TensorDict({"agent": {"observation": torch.randn(4, 3, 18)}}, batch_size=[4])
        >>> with set_exploration_type(ExplorationType.RANDOM):
        ...     a = cont(td)["agent", "action"]
        >>> a.shape, bool(((a >= 0) & (a <= 1)).all())
        (torch.Size([4, 3, 5]), True)
    """

    def __init__(
        self,
        group_specs: Mapping[str, MAACActorGroupSpec | AttentionCriticGroupSpec],
        *,
        hidden_dim: int = 128,
        share_params: bool | Mapping[str, bool] = False,
        input_norm: bool = True,
        negative_slope: float = 0.01,
        norm_momentum: float = 0.1,
        norm_track_running_stats: bool = True,
        action_specs: Mapping | None = None,
        obs_encoders: Mapping[str, nn.Module] | None = None,
        device: torch.device | str | None = None,
    ) -> None:
        if not isinstance(group_specs, Mapping) or not group_specs:
            raise ValueError("group_specs must be a non-empty mapping of group name -> spec")
        if hidden_dim < 1:
            raise ValueError(f"hidden_dim must be >= 1, got {hidden_dim}")
        resolved = {name: _as_actor_spec(name, spec) for name, spec in group_specs.items()}
        action_specs = dict(action_specs or {})
        unknown = sorted(set(action_specs) - set(resolved))
        if unknown:
            raise ValueError(f"action_specs names unknown group(s) {unknown}")
        encoders = dict(obs_encoders or {})
        unknown = sorted(set(encoders) - set(resolved))
        if unknown:
            raise ValueError(
                f"obs_encoders names unknown group(s) {unknown}; the groups are {list(resolved)}"
            )
        shared = per_group_flags(share_params, list(resolved), "share_params")
        norm_kwargs = {"momentum": norm_momentum, "track_running_stats": norm_track_running_stats}
        actors = []
        for (name, spec), share in zip(resolved.items(), shared):
            net = _MAACPolicyNet(
                spec.n_agents,
                spec.obs_dim,
                spec.n_actions,
                hidden_dim=hidden_dim,
                shared=share,
                input_norm=input_norm,
                negative_slope=negative_slope,
                norm_kwargs=norm_kwargs,
                device=device,
                continuous=spec.continuous,
                encoder=encoders.get(name),
                group=name,
            )
            if spec.continuous:
                low, high = spec.bounds()
                params_module = TensorDictModule(
                    net, in_keys=[spec.obs_key], out_keys=[spec.logits_key, spec.scale_key]
                )
                actors.append(
                    ProbabilisticActor(
                        params_module,
                        in_keys={"loc": spec.logits_key, "scale": spec.scale_key},
                        out_keys=[spec.action_key],
                        spec=action_specs.get(name, spec.action_spec()),
                        distribution_class=TanhNormal,
                        distribution_kwargs={"low": low.to(device), "high": high.to(device)},
                        return_log_prob=True,
                        log_prob_key=spec.log_prob_key,
                    )
                )
                continue
            logits_module = TensorDictModule(
                net, in_keys=[spec.obs_key], out_keys=[spec.logits_key]
            )
            actors.append(
                ProbabilisticActor(
                    logits_module,
                    in_keys={"logits": spec.logits_key},
                    out_keys=[spec.action_key],
                    spec=action_specs.get(name, spec.action_spec()),
                    distribution_class=OneHotCategorical if spec.one_hot else Categorical,
                    return_log_prob=True,
                    log_prob_key=spec.log_prob_key,
                )
            )
        super().__init__(*actors)
        self._group_specs = resolved

    @property
    def group_specs(self) -> dict[str, MAACActorGroupSpec]:
        """The groups' specs with every key resolved."""
        return dict(self._group_specs)

    @property
    def group_names(self) -> list[str]:
        """The group names, in the order the actors run."""
        return list(self._group_specs)

    def policy_parameter_groups(self) -> list[tuple[list[nn.Parameter], int]]:
        """Each group's policy parameters with the number of policies stacked in them.

        Unshared parameters are stacked over agents (leading dimension ``n_agents``), so clipping
        "each policy's" gradient norm, as MAAC does, means one norm per slice: the trainer uses
        ``(params, n_agents)``; a shared network is one policy, ``(params, 1)``, and so is a
        group's observation encoder (shared by its agents).
        """
        out = []
        for g, spec in self._group_specs.items():
            nets = [m for m in self.group_actor(g).modules() if isinstance(m, _MAACPolicyNet)]
            # an observation encoder is shared by the group's agents: clipped as one
            encoders = {
                id(p) for net in nets if net.encoder is not None for p in net.encoder.parameters()
            }
            params = [p for net in nets for p in net.parameters() if id(p) not in encoders]
            shared = all(net.shared for net in nets)
            out.append((params, 1 if shared else spec.n_agents))
            if encoders:
                out.append(([p for net in nets for p in net.parameters() if id(p) in encoders], 1))
        return out

    def group_actor(self, group: str) -> ProbabilisticActor:
        """The :class:`~torchrl.modules.ProbabilisticActor` of one group (e.g. for ``get_dist``)."""
        if group not in self._group_specs:
            raise ValueError(f"Unknown group {group!r}; the groups are {self.group_names}")
        return self.module[self.group_names.index(group)]

    @classmethod
    def from_env(
        cls,
        env,
        *,
        groups: Sequence[str] | None = None,
        obs_key: str = "observation",
        action_key: str = "action",
        **kwargs,
    ) -> MAACActor:
        """Builds the actor from a TorchRL multi-agent env's specs.

        Groups come from ``env.group_map``; the action layout (indices or one-hot, or a
        continuous group's bounds from a ``Bounded`` spec) and spec from each group's
        ``(g, action_key)`` action spec.

        Args:
            env (EnvBase): a TorchRL env with a ``group_map`` and discrete or bounded
                continuous actions.

        Keyword Args:
            groups (sequence of str, optional): a subset of the env's groups. Defaults to all.
            obs_key (str): the observation entry inside each group. Defaults to ``"observation"``.
            action_key (str): the action entry inside each group. Defaults to ``"action"``.
            **kwargs: forwarded to :class:`MAACActor`.

        Examples:
            >>> from torchrl_sparse_attn.testing import make_random_teams_env
            >>> actor = MAACActor.from_env(make_random_teams_env(), hidden_dim=16)
            >>> actor.group_names
            ['scout', 'base']
        """
        critic_specs = group_specs_from_env(
            env, groups=groups, obs_key=obs_key, action_key=action_key, mask_key=None
        )
        action_spec_tree = env.full_action_spec_unbatched
        specs, action_specs = {}, {}
        for g, cs in critic_specs.items():
            a_spec = action_spec_tree[g, action_key]
            bounds = {}
            if cs.continuous:
                bounds = {"action_low": a_spec.space.low, "action_high": a_spec.space.high}
            specs[g] = MAACActorGroupSpec(
                n_agents=cs.n_agents,
                obs_dim=cs.obs_dim,
                n_actions=cs.n_actions,
                obs_key=cs.obs_key,
                action_key=cs.action_key,
                one_hot=isinstance(a_spec, OneHot),
                continuous=cs.continuous,
                obs_shape=cs.obs_shape,
                **bounds,
            ).resolve(g)
            action_specs[g] = a_spec.clone()
        return cls(specs, action_specs=action_specs, **kwargs)


def make_maac_actor(
    env_or_group_specs,
    *,
    hidden_dim: int = 128,
    share_params: bool | Mapping[str, bool] = False,
    input_norm: bool = True,
    **kwargs,
) -> MAACActor:
    """MAAC's policies for every group of an env (or of explicit group specs), as one actor.

    Args:
        env_or_group_specs (EnvBase or Mapping[str, MAACActorGroupSpec |
            AttentionCriticGroupSpec]): a TorchRL multi-agent env (read with
            :meth:`MAACActor.from_env`) or group name -> spec.

    Keyword Args:
        hidden_dim (int): width of both hidden layers. Defaults to ``128``.
        share_params (bool or Mapping[str, bool]): share each group's network across its
            agents. Defaults to ``False``.
        input_norm (bool): MAAC's input ``BatchNorm1d(affine=False)``. Defaults to ``True``.
        **kwargs: forwarded to :class:`MAACActor` (or :meth:`MAACActor.from_env`).

    Returns:
        MAACActor: a :class:`~tensordict.nn.TensorDictSequential` of one
        :class:`~torchrl.modules.ProbabilisticActor` per group.

    Examples:
        >>> from torchrl_sparse_attn.actor import MAACActorGroupSpec, make_maac_actor
        >>> actor = make_maac_actor({"agent": MAACActorGroupSpec(3, 10, 5)}, share_params=True)
        >>> actor.group_names
        ['agent']
    """
    common = {"hidden_dim": hidden_dim, "share_params": share_params, "input_norm": input_norm}
    if isinstance(env_or_group_specs, Mapping):
        return MAACActor(env_or_group_specs, **common, **kwargs)
    if isinstance(env_or_group_specs, EnvBase):
        return MAACActor.from_env(env_or_group_specs, **common, **kwargs)
    raise TypeError(
        "make_maac_actor expects a TorchRL multi-agent env or a mapping of group specs, "
        f"got {type(env_or_group_specs).__name__}"
    )
