"""MAAC's attention critic with a pluggable attention normalizer, as a TorchRL module.

:class:`SparseAttentionCritic` is the centralized critic of MAAC (every agent's Q-values come
from its own observation plus an attention-weighted summary of all other agents' observations
and actions), with the attention weights produced by softmax (MAAC), γ-sparsemax (SparseMAAC)
or 1.5-entmax.

References:
    - Iqbal, S. and Sha, F. *Actor-Attention-Critic for Multi-Agent Reinforcement Learning.*
      ICML 2019. https://arxiv.org/abs/1810.02912
    - *SparseMAAC: Sparse Attention for Multi-agent Reinforcement Learning.*
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Literal

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torch.nn import functional as F
from torchrl.data import Categorical, OneHot

from torchrl_sparse_attn.normalizers import make_normalizer

__all__ = ["AttentionCriticGroupSpec", "SparseAttentionCritic"]

Normalizer = Callable[..., torch.Tensor]


@dataclasses.dataclass
class AttentionCriticGroupSpec:
    """Sizes and tensordict keys of one agent group for :class:`SparseAttentionCritic`.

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
        >>> from torchrl_sparse_attn.critic import AttentionCriticGroupSpec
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

    def resolve(self, group: str) -> AttentionCriticGroupSpec:
        """Returns a copy with every default key filled in for the group named ``group``."""
        defaults = {
            "obs_key": (group, "observation"),
            "action_key": (group, "action"),
            "value_key": (group, "action_value"),
            "attention_key": (group, "attention"),
            "attention_reg_key": (group, "attention_reg"),
        }
        filled = {k: v for k, v in defaults.items() if getattr(self, k) is None}
        return dataclasses.replace(self, **filled)


def _resolve_normalizer(normalizer: str | Normalizer, gamma: float) -> Normalizer:
    if isinstance(gamma, bool) or not isinstance(gamma, (int, float)) or not gamma > 0:
        raise ValueError(f"gamma must be a positive number, got {gamma!r}.")
    if callable(normalizer):
        return normalizer
    # make_normalizer owns the list of names (and rejects unknown ones with the valid list).
    if isinstance(normalizer, str) and normalizer.strip().lower() == "sparsemax":
        return make_normalizer(normalizer, gamma=float(gamma))
    return make_normalizer(normalizer)


def _per_group_flags(
    value: bool | Mapping[str, bool], group_names: Sequence[str], what: str
) -> list[bool]:
    if isinstance(value, Mapping):
        unknown = sorted(set(value) - set(group_names))
        if unknown:
            raise ValueError(
                f"{what} names unknown group(s) {unknown}; the groups are {list(group_names)}."
            )
        return [bool(value.get(g, False)) for g in group_names]
    return [bool(value)] * len(group_names)


def _uniform_(tensor: torch.Tensor, fan_in: int) -> None:
    # nn.Linear's default initialization amounts to U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for both
    # weight and bias; the stacked layers use the same so that they train like MAAC's.
    bound = 1.0 / math.sqrt(fan_in) if fan_in > 0 else 0.0
    nn.init.uniform_(tensor, -bound, bound)


# Output widths up to which _StackedLinear computes the transposed product (see its forward).
_NARROW_OUT = 16


class _StackedLinear(nn.Module):
    """One affine layer per agent (or one shared by all), applied to agent-major inputs.

    Inputs are ``[n_agents, M, in_features]`` and outputs ``[n_agents, M, out_features]``; the
    per-agent case is a single batched matmul over the agent dimension.
    """

    def __init__(
        self,
        n_agents: int,
        in_features: int,
        out_features: int,
        *,
        shared: bool,
        bias: bool = True,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        self.n_agents = n_agents
        self.in_features = in_features
        self.out_features = out_features
        self.shared = shared
        n_copies = 1 if shared else n_agents
        self.weight = nn.Parameter(torch.empty(n_copies, in_features, out_features, device=device))
        if bias:
            self.bias = nn.Parameter(torch.empty(n_copies, 1, out_features, device=device))
        else:
            self.register_parameter("bias", None)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        _uniform_(self.weight, self.in_features)
        if self.bias is not None:
            _uniform_(self.bias, self.in_features)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.shared:
            # One large GEMM over agents x batch beats a broadcast bmm.
            n, m, _ = x.shape
            flat = x.reshape(n * m, self.in_features)
            if self.bias is None:
                out = flat @ self.weight[0]
            else:
                out = torch.addmm(self.bias[0], flat, self.weight[0])
            return out.reshape(n, m, self.out_features)
        if self.out_features <= _NARROW_OUT:
            # A narrow output (the Q head's |A| columns) as [M, in] x [in, out] runs an order of
            # magnitude below peak on CPU, and so does its weight gradient x^T g; the transposed
            # products W^T x^T and g^T x stream the long M dimension instead.
            w_t, x_t = self.weight.transpose(1, 2), x.transpose(1, 2)
            if self.bias is None:
                return torch.bmm(w_t, x_t).transpose(1, 2)
            return torch.baddbmm(self.bias.transpose(1, 2), w_t, x_t).transpose(1, 2)
        if self.bias is None:
            return torch.bmm(x, self.weight)
        return torch.baddbmm(self.bias, x, self.weight)

    def extra_repr(self) -> str:
        return (
            f"n_agents={self.n_agents}, in_features={self.in_features}, "
            f"out_features={self.out_features}, shared={self.shared}, "
            f"bias={self.bias is not None}"
        )


class _AgentBatchNorm(nn.Module):
    """``BatchNorm1d(affine=False)`` with separate statistics per agent, on ``[n, M, d]`` inputs.

    Statistics are taken over the flattened batch ``M`` for each agent and feature, as MAAC's
    per-agent ``BatchNorm1d`` does (biased variance to normalize, unbiased variance in the
    running statistics, as torch). Differences from ``nn.BatchNorm1d``:

    - with a ``present`` mask ``[n, M]``, only the samples where the agent is present count:
      placeholder observations of absent agents neither shift the statistics nor, through
      them, anybody's output;
    - fewer than two (present) samples in train mode (e.g. a single environment step) have no
      variance, so the running statistics are used (and left unchanged) instead of raising;
    - with ``track_running_stats=False`` there are no buffers and batch statistics are used in
      both modes (what ``torch.func.replace_all_batch_norm_modules_`` does to torch's layers),
      which makes the module stateless and safe under any ``torch.vmap``.

    The running statistics are updated in place in train mode. The statistics only depend on
    the inputs, so under ``torch.vmap`` over parameter copies (TorchRL's losses) every copy
    gets the same update: into its own buffers when they are vmapped with the parameters
    (``TensorDict.from_module`` includes them), or once into the shared buffers otherwise.
    Vmapping over the *inputs* in train mode with unvmapped buffers raises (an unbatched
    buffer cannot absorb a batched update); use eval mode or ``track_running_stats=False``.
    """

    def __init__(
        self,
        n_agents: int,
        num_features: int,
        *,
        momentum: float = 0.1,
        eps: float = 1e-5,
        track_running_stats: bool = True,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        self.n_agents = n_agents
        self.num_features = num_features
        self.momentum = momentum
        self.eps = eps
        self.track_running_stats = track_running_stats
        if track_running_stats:
            self.register_buffer("running_mean", torch.zeros(n_agents, num_features, device=device))
            self.register_buffer("running_var", torch.ones(n_agents, num_features, device=device))
        else:
            self.register_buffer("running_mean", None)
            self.register_buffer("running_var", None)

    def forward(self, x: torch.Tensor, present: torch.Tensor | None = None) -> torch.Tensor:
        if present is None:
            mean, var = self._full_batch_stats(x)
        else:
            mean, var = self._masked_batch_stats(x, present)
        return (x - mean) * torch.rsqrt(var + self.eps)

    def _full_batch_stats(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        m = x.shape[1]
        if self.track_running_stats and not (self.training and m > 1):
            return self.running_mean.unsqueeze(1), self.running_var.unsqueeze(1)
        # One pass over x for both statistics instead of two.
        var, mean = torch.var_mean(x, dim=1, unbiased=False, keepdim=True)
        if self.training and self.track_running_stats:
            with torch.no_grad():
                # mul_/add_ rather than lerp_: they have vmap batching rules.
                keep = 1.0 - self.momentum
                self.running_mean.mul_(keep).add_(mean.squeeze(1), alpha=self.momentum)
                self.running_var.mul_(keep).add_(var.squeeze(1), alpha=self.momentum * m / (m - 1))
        return mean, var

    def _masked_batch_stats(
        self, x: torch.Tensor, present: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        if self.track_running_stats and not self.training:
            return self.running_mean.unsqueeze(1), self.running_var.unsqueeze(1)
        w = present.to(x.dtype).unsqueeze(-1)  # [n, M, 1]
        count = w.sum(dim=1, keepdim=True)  # [n, 1, 1]
        mean = (x * w).sum(dim=1, keepdim=True) / count.clamp_min(1.0)
        var = ((x - mean).square() * w).sum(dim=1, keepdim=True) / count.clamp_min(1.0)
        if not self.track_running_stats:
            return mean, var
        # Same rule as the unmasked path, per agent: fewer than two samples -> running stats.
        enough = count > 1
        run_mean = self.running_mean.unsqueeze(1)
        run_var = self.running_var.unsqueeze(1)
        with torch.no_grad():
            keep = 1.0 - self.momentum
            unbiased = var * count / (count - 1).clamp_min(1.0)
            new_mean = torch.where(enough, keep * run_mean + self.momentum * mean, run_mean)
            new_var = torch.where(enough, keep * run_var + self.momentum * unbiased, run_var)
            self.running_mean.copy_(new_mean.squeeze(1))
            self.running_var.copy_(new_var.squeeze(1))
        return torch.where(enough, mean, run_mean), torch.where(enough, var, run_var)

    def extra_repr(self) -> str:
        return (
            f"n_agents={self.n_agents}, num_features={self.num_features}, "
            f"momentum={self.momentum}, eps={self.eps}, "
            f"track_running_stats={self.track_running_stats}"
        )


class _NoNorm(nn.Module):
    """Stands in for :class:`_AgentBatchNorm` when input normalization is switched off."""

    def forward(self, x: torch.Tensor, present: torch.Tensor | None = None) -> torch.Tensor:
        return x


def _make_norm(enabled: bool, n_agents: int, num_features: int, **kwargs) -> nn.Module:
    if enabled:
        return _AgentBatchNorm(n_agents, num_features, **kwargs)
    return _NoNorm()


def _check_obs(obs: torch.Tensor, group: str, n_agents: int, obs_dim: int) -> None:
    if obs.ndim < 2 or tuple(obs.shape[-2:]) != (n_agents, obs_dim):
        raise ValueError(
            f"Group {group!r}: expected observations of shape [*B, {n_agents}, {obs_dim}], "
            f"got {tuple(obs.shape)}."
        )
    if not obs.is_floating_point():
        raise ValueError(f"Group {group!r}: observations must be floating point, got {obs.dtype}.")


def _action_one_hot(
    action: torch.Tensor, obs: torch.Tensor, group: str, n_actions: int
) -> torch.Tensor:
    """Returns the actions of one group as a float one-hot ``[*B, n, A]`` in ``obs``'s dtype."""
    batch_agents = obs.shape[:-1]
    if action.shape == batch_agents:
        if action.is_floating_point() or action.dtype == torch.bool:
            raise ValueError(
                f"Group {group!r}: categorical actions of shape {tuple(action.shape)} must be "
                f"integer indices, got {action.dtype}."
            )
        # Compared against arange rather than F.one_hot, which reads the values (not vmap-safe).
        classes = torch.arange(n_actions, device=action.device)
        return (action.unsqueeze(-1) == classes).to(obs.dtype)
    if action.shape == (*batch_agents, n_actions):
        return action.to(obs.dtype)
    raise ValueError(
        f"Group {group!r}: expected actions as categorical indices [*B, n_agents] = "
        f"{tuple(batch_agents)} or one-hot [*B, n_agents, n_actions] = "
        f"{(*batch_agents, n_actions)}, got {tuple(action.shape)}."
    )


def _check_mask(mask: torch.Tensor, obs: torch.Tensor, group: str) -> torch.Tensor:
    if mask.shape == (*obs.shape[:-1], 1):
        mask = mask.squeeze(-1)
    if mask.shape != obs.shape[:-1]:
        raise ValueError(
            f"Group {group!r}: expected a mask of shape [*B, n_agents] = {tuple(obs.shape[:-1])}, "
            f"got {tuple(mask.shape)}."
        )
    return mask.to(torch.bool)


class _GroupCriticNet(nn.Module):
    """The per-agent parts of MAAC's critic for one group: input norms, encoders and Q head."""

    def __init__(
        self,
        spec: AttentionCriticGroupSpec,
        *,
        hidden_dim: int,
        shared: bool,
        input_norm: bool,
        norm_kwargs: dict,
        device: torch.device | str | None,
    ) -> None:
        super().__init__()
        n, d, a = spec.n_agents, spec.obs_dim, spec.n_actions
        self.n_agents = n
        self.obs_dim = d
        self.n_actions = a
        self.shared = shared
        # A shared network needs to know which agent it is computing for: the agent's one-hot
        # index is appended to its (normalized) inputs.
        id_dim = n if shared else 0
        self.sa_norm = _make_norm(input_norm, n, d + a, device=device, **norm_kwargs)
        self.sa_encoder = _StackedLinear(
            n, d + a + id_dim, hidden_dim, shared=shared, device=device
        )
        self.s_norm = _make_norm(input_norm, n, d, device=device, **norm_kwargs)
        self.s_encoder = _StackedLinear(n, d + id_dim, hidden_dim, shared=shared, device=device)
        self.q_hidden = _StackedLinear(n, 2 * hidden_dim, hidden_dim, shared=shared, device=device)
        self.q_out = _StackedLinear(n, hidden_dim, a, shared=shared, device=device)

    def _with_agent_id(self, x: torch.Tensor) -> torch.Tensor:
        if not self.shared:
            return x
        n, m, _ = x.shape
        ids = torch.eye(n, dtype=x.dtype, device=x.device).unsqueeze(1).expand(n, m, n)
        return torch.cat([x, ids], dim=-1)

    def encode(
        self,
        obs: torch.Tensor,
        action: torch.Tensor,
        present: torch.Tensor | None,
        slope: float,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Agent-major ``obs [n, M, d]``, ``action [n, M, A]`` -> ``(e, s)``, each ``[n, M, h]``."""
        sa = self._with_agent_id(self.sa_norm(torch.cat([obs, action], dim=-1), present))
        s = self._with_agent_id(self.s_norm(obs, present))
        e = F.leaky_relu(self.sa_encoder(sa), slope)
        s = F.leaky_relu(self.s_encoder(s), slope)
        return e, s

    def q_values(self, s: torch.Tensor, x: torch.Tensor, slope: float) -> torch.Tensor:
        h = F.leaky_relu(self.q_hidden(torch.cat([s, x], dim=-1)), slope)
        return self.q_out(h)


class _AttentionCriticNet(nn.Module):
    """The math of :class:`SparseAttentionCritic`, free of tensordict.

    :meth:`compute` takes per-group lists of observations, actions and optional masks and
    returns per-group lists of Q-values, attention weights and attention regularizers;
    :meth:`forward` takes the same tensors flat, in the order of the wrapper's ``in_keys``.
    """

    def __init__(
        self,
        group_specs: Mapping[str, AttentionCriticGroupSpec],
        *,
        normalizer: Normalizer,
        hidden_dim: int,
        n_heads: int,
        input_norm: bool,
        share_params: Sequence[bool],
        return_attention: bool,
        negative_slope: float,
        norm_kwargs: dict,
        device: torch.device | str | None,
    ) -> None:
        super().__init__()
        self.group_names = list(group_specs)
        self.specs = list(group_specs.values())
        self.n_agents = [s.n_agents for s in self.specs]
        self.n_total = sum(self.n_agents)
        self.has_mask = [s.mask_key is not None for s in self.specs]
        self.hidden_dim = hidden_dim
        self.n_heads = n_heads
        self.head_dim = hidden_dim // n_heads
        self.negative_slope = negative_slope
        self.return_attention = return_attention
        self.normalizer = normalizer
        self.groups = nn.ModuleList(
            _GroupCriticNet(
                spec,
                hidden_dim=hidden_dim,
                shared=shared,
                input_norm=input_norm,
                norm_kwargs=norm_kwargs,
                device=device,
            )
            for spec, shared in zip(self.specs, share_params)
        )
        # All heads side by side in one layer each: MAAC's per-head extractors are independent
        # linear maps of the same input, so concatenating their outputs is the same function.
        self.query = nn.Linear(hidden_dim, hidden_dim, bias=False, device=device)
        self.key = nn.Linear(hidden_dim, hidden_dim, bias=False, device=device)
        self.value = nn.Linear(hidden_dim, hidden_dim, device=device)

    def shared_modules(self) -> list[nn.Module]:
        """The modules MAAC scales by 1/N: attention extractors and state-action encoders."""
        return [self.key, self.query, self.value] + [g.sa_encoder for g in self.groups]

    def _split_inputs(self, inputs: Sequence[torch.Tensor]):
        per_group = 2
        expected = sum(per_group + int(m) for m in self.has_mask)
        if len(inputs) != expected:
            raise ValueError(f"Expected {expected} input tensors, got {len(inputs)}.")
        observations, actions, masks = [], [], []
        it = iter(inputs)
        for has_mask in self.has_mask:
            observations.append(next(it))
            actions.append(next(it))
            masks.append(next(it) if has_mask else None)
        return observations, actions, masks

    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        values, attentions, regs = self.compute(*self._split_inputs(inputs))
        if self.return_attention:
            return (*values, *attentions, *regs)
        return tuple(values)

    def compute(
        self,
        observations: Sequence[torch.Tensor],
        actions: Sequence[torch.Tensor],
        masks: Sequence[torch.Tensor | None] | None = None,
    ) -> tuple[list[torch.Tensor], list[torch.Tensor], list[torch.Tensor]]:
        """Q-values, attention weights and attention regularizers of every group.

        Args:
            observations: per group, ``[*B, n_g, obs_dim_g]``.
            actions: per group, categorical ``[*B, n_g]`` or one-hot ``[*B, n_g, A_g]``.
            masks: per group, ``None`` or boolean ``[*B, n_g]`` (``True`` = present).

        Returns:
            ``(values, attentions, regs)``: per group ``[*B, n_g, A_g]``,
            ``[*B, n_g, n_heads, N]`` and ``[*B, n_g]``.
        """
        if masks is None:
            masks = [None] * len(self.specs)
        if not (len(observations) == len(actions) == len(masks) == len(self.specs)):
            raise ValueError(
                f"Expected one observation, action and mask entry for each of the "
                f"{len(self.specs)} groups {self.group_names}."
            )
        batch_shape = None
        enc_e, enc_s, presence = [], [], []
        for name, spec, net, obs, action, mask in zip(
            self.group_names, self.specs, self.groups, observations, actions, masks
        ):
            _check_obs(obs, name, spec.n_agents, spec.obs_dim)
            if batch_shape is None:
                batch_shape = obs.shape[:-2]
            elif obs.shape[:-2] != batch_shape:
                raise ValueError(
                    f"Group {name!r}: batch shape {tuple(obs.shape[:-2])} differs from the "
                    f"first group's {tuple(batch_shape)}."
                )
            one_hot = _action_one_hot(action, obs, name, spec.n_actions)
            # Agent-major [n, M, d] so that every per-agent layer is one bmm over agents.
            obs_am = obs.reshape(-1, spec.n_agents, spec.obs_dim).transpose(0, 1)
            act_am = one_hot.reshape(-1, spec.n_agents, spec.n_actions).transpose(0, 1)
            present = None
            if mask is not None:
                present = _check_mask(mask, obs, name).reshape(-1, spec.n_agents)
            presence.append(present)
            e, s = net.encode(
                obs_am, act_am, None if present is None else present.T, self.negative_slope
            )
            enc_e.append(e)
            enc_s.append(s)

        n_total, n_heads, head_dim = self.n_total, self.n_heads, self.head_dim
        e_all = enc_e[0] if len(enc_e) == 1 else torch.cat(enc_e, dim=0)  # [N, M, hidden]
        s_all = enc_s[0] if len(enc_s) == 1 else torch.cat(enc_s, dim=0)
        m = e_all.shape[1]

        def heads(t: torch.Tensor) -> torch.Tensor:  # [N, M, H*dh] -> [M, H, N, dh]
            return t.reshape(n_total, m, n_heads, head_dim).permute(1, 2, 0, 3)

        q = heads(self.query(s_all))
        k = heads(self.key(e_all))
        v = heads(F.leaky_relu(self.value(e_all), self.negative_slope))
        logits = q @ k.transpose(-1, -2)  # [M, H, N(query), N(key)], unscaled

        allowed = ~torch.eye(n_total, dtype=torch.bool, device=logits.device)
        if any(p is not None for p in presence):
            present = torch.cat(
                [
                    p if p is not None else torch.ones(m, n, dtype=torch.bool, device=logits.device)
                    for p, n in zip(presence, self.n_agents)
                ],
                dim=-1,
            )  # [M, N]
            allowed = allowed & present[:, None, None, :]
        else:
            allowed = allowed.expand(1, 1, n_total, n_total)
        allowed = allowed.expand(m, n_heads, n_total, n_total)

        weights = self.normalizer(logits / math.sqrt(head_dim), dim=-1, mask=allowed)
        x = weights @ v  # [M, H, N, dh]
        x = x.permute(2, 0, 1, 3).reshape(n_total, m, n_heads * head_dim)

        values, attentions, regs = [], [], []
        lead = tuple(batch_shape)
        offsets = [0]
        for n in self.n_agents:
            offsets.append(offsets[-1] + n)
        allowed_f = allowed.to(logits.dtype)
        n_valid = allowed_f.sum(-1).clamp_min(1.0)
        # MAAC's regularizer: per head, the mean squared raw logit over the attended agents.
        reg_all = ((logits.square() * allowed_f).sum(-1) / n_valid).sum(1)  # [M, N]
        attn_all = weights.transpose(1, 2)  # [M, N(query), H, N(key)]
        # split rather than slicing: the backward of a slice zero-fills a full-size gradient
        # per group, split's backward is one cat.
        x_groups = x.split(self.n_agents, dim=0)
        for net, s_g, x_g, lo, hi in zip(self.groups, enc_s, x_groups, offsets[:-1], offsets[1:]):
            n = hi - lo
            qv = net.q_values(s_g, x_g, self.negative_slope)  # [n, M, A]
            values.append(qv.transpose(0, 1).reshape(*lead, n, net.n_actions))
            attentions.append(attn_all[:, lo:hi].reshape(*lead, n, n_heads, n_total))
            regs.append(reg_all[:, lo:hi].reshape(*lead, n))
        return values, attentions, regs


class SparseAttentionCritic(TensorDictModule):
    r"""MAAC's attention critic over one or several agent groups, with a pluggable normalizer.

    For every agent ``i`` of every group it writes ``Q_i(o, a_{-i}, ·)``: the Q-value of each of
    its actions given everybody's observations and the other agents' actions (MAAC's
    "all-action" head; agent ``i``'s own action never enters its own row). Per agent (own
    parameters unless shared): a state-action encoder ``e_i = LeakyReLU(W(BN(o_i ‖ a_i)))``, a
    state encoder ``s_i = LeakyReLU(W(BN(o_i)))`` and a Q head
    ``Linear(2h, h) → LeakyReLU → Linear(h, |A_i|)`` on ``s_i ‖ x_i``. Shared by all agents of
    all groups, ``n_heads`` heads of width ``h / n_heads``: query ``W_q s_i``, key ``W_k e_j``,
    value ``LeakyReLU(W_v e_j + b)``, and

    .. math::
        w_{ij} = \mathrm{normalize}_j\left(q_i^\top k_j / \sqrt{d_{head}}\right),\qquad
        x_i = \big\Vert_{heads} \sum_{j \ne i} w_{ij} v_j

    over all ``N`` agents of all groups except ``i`` itself and absent (masked) agents.
    ``normalize`` is softmax for MAAC and γ-sparsemax for SparseMAAC.

    The forward pass has no Python loop over agents or heads: per-agent layers are one batched
    matmul per group and the attention is one batched matmul over all agents. It is safe under
    ``torch.vmap`` (no ``.item()``, no data-dependent shapes), as TorchRL losses require.

    Args:
        group_specs (Mapping[str, AttentionCriticGroupSpec]): group name -> sizes and keys, in
            the order the agents are laid out in the attention's last dimension.

    Keyword Args:
        normalizer (str or callable): ``"softmax"``, ``"sparsemax"`` (γ-sparsemax with
            ``gamma``) or ``"entmax15"``, built with
            :func:`torchrl_sparse_attn.normalizers.make_normalizer`; or any callable
            ``f(z, dim=-1, mask=None)``. Defaults to ``"softmax"``.
        gamma (float): γ of γ-sparsemax, > 0 (smaller is sparser). Defaults to ``1.0``.
        hidden_dim (int): width of the encoders, the Q head and the attention (all heads
            together). Defaults to ``128``.
        n_heads (int): number of attention heads; must divide ``hidden_dim``. Defaults to ``4``.
        input_norm (bool): MAAC's ``BatchNorm1d(affine=False)`` on the encoders' inputs, per
            agent. Defaults to ``True``.
        share_params (bool or Mapping[str, bool]): share the encoders and the Q head across
            the agents of a group (all groups, or per group name); a shared network receives
            the agent's one-hot index as an extra input. Defaults to ``False``.
        return_attention (bool): also write the attention weights and the attention-logit
            regularizer. Defaults to ``False``.
        negative_slope (float): slope of the LeakyReLUs. Defaults to ``0.01`` (torch's).
        norm_momentum (float): momentum of the running statistics. Defaults to ``0.1``.
        norm_track_running_stats (bool): keep running statistics for eval mode. ``False``
            always normalizes with batch statistics (no buffers, like
            ``torch.func.replace_all_batch_norm_modules_``). Defaults to ``True``.
        device (torch.device, optional): where the parameters are created. Defaults to ``None``.

    Keys:
        Reads, per group ``g``: ``obs_key`` ``[*B, n_g, obs_dim_g]``; ``action_key`` as integer
        indices ``[*B, n_g]`` or one-hot ``[*B, n_g, A_g]``; ``mask_key`` ``[*B, n_g]`` if set.
        Writes ``value_key`` ``[*B, n_g, A_g]`` and, with ``return_attention=True``,
        ``attention_key`` ``[*B, n_g, n_heads, N]`` (rows sum to 1 over the attended agents,
        exactly 0 on the agent itself and on absent agents; columns in group order) and
        ``attention_reg_key`` ``[*B, n_g]``: for each agent, the sum over heads of the mean over
        its attended agents of the squared unscaled logit ``q_i · k_j``. MAAC's critic loss adds
        ``1e-3`` times it, averaged over the batch and summed over agents. The rows of absent
        agents are computed like any other (from their own inputs); the loss should mask them.

    .. note::
        Batch normalization follows ``nn.BatchNorm1d``: batch statistics (and running-statistics
        updates) in train mode, running statistics in eval mode, with statistics per agent over
        all leading batch dimensions. A single-sample batch in train mode uses the running
        statistics. With a mask, an agent's statistics only count the samples where it is
        present, so absent agents' placeholder inputs change nobody's output.

        Under ``torch.vmap`` over parameter copies, as TorchRL's losses run it, eval mode is
        stateless. In train mode the running statistics are updated in place; they depend on
        the inputs only, so each copy gets the update a plain call would make (into its own
        buffers if they are vmapped with the parameters, as ``TensorDict.from_module``
        includes them; once into the shared buffers otherwise). Vmapping over the *inputs* in
        train mode raises, as an unbatched buffer cannot take a batched update: use eval mode
        there, or ``norm_track_running_stats=False`` (always batch statistics, no buffers, like
        ``torch.func.replace_all_batch_norm_modules_``).

    .. note::
        MAAC scales the gradients of the parameters every agent's output depends on by ``1/N``:
        :meth:`shared_parameters` lists them (the attention extractors and the state-action
        encoders, as in the reference code).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_sparse_attn.critic import AttentionCriticGroupSpec, SparseAttentionCritic
        >>> specs = {
        ...     "rover": AttentionCriticGroupSpec(n_agents=4, obs_dim=13, n_actions=5),
        ...     "tower": AttentionCriticGroupSpec(n_agents=4, obs_dim=8, n_actions=5),
        ... }
        >>> critic = SparseAttentionCritic(
        ...     specs, normalizer="sparsemax", gamma=0.1, return_attention=True
        ... )
        >>> td = TensorDict(
        ...     {
        ...         "rover": {"observation": torch.randn(32, 4, 13),
        ...                   "action": torch.randint(5, (32, 4))},
        ...         "tower": {"observation": torch.randn(32, 4, 8),
        ...                   "action": torch.randint(5, (32, 4))},
        ...     },
        ...     batch_size=[32],
        ... )
        >>> td = critic(td)
        >>> td["rover", "action_value"].shape
        torch.Size([32, 4, 5])
        >>> td["tower", "attention"].shape  # 4 heads over all 8 agents
        torch.Size([32, 4, 4, 8])
        >>> bool((td["rover", "attention"][:, 0, :, 0] == 0).all())  # never attends to itself
        True
        >>> td["rover", "attention_reg"].shape
        torch.Size([32, 4])
    """

    def __init__(
        self,
        group_specs: Mapping[str, AttentionCriticGroupSpec],
        *,
        normalizer: Literal["softmax", "sparsemax", "entmax15"] | Normalizer = "softmax",
        gamma: float = 1.0,
        hidden_dim: int = 128,
        n_heads: int = 4,
        input_norm: bool = True,
        share_params: bool | Mapping[str, bool] = False,
        return_attention: bool = False,
        negative_slope: float = 0.01,
        norm_momentum: float = 0.1,
        norm_track_running_stats: bool = True,
        device: torch.device | str | None = None,
    ) -> None:
        if not isinstance(group_specs, Mapping) or not group_specs:
            raise ValueError("group_specs must be a non-empty mapping of group name -> spec.")
        resolved = {}
        for name, spec in group_specs.items():
            if not isinstance(spec, AttentionCriticGroupSpec):
                raise TypeError(
                    f"group_specs[{name!r}] must be an AttentionCriticGroupSpec, got {type(spec)}."
                )
            for field in ("n_agents", "obs_dim", "n_actions"):
                if int(getattr(spec, field)) < 1:
                    raise ValueError(f"group_specs[{name!r}].{field} must be >= 1.")
            resolved[name] = spec.resolve(name)
        if hidden_dim < 1 or n_heads < 1 or hidden_dim % n_heads:
            raise ValueError(
                f"hidden_dim ({hidden_dim}) must be a positive multiple of n_heads ({n_heads})."
            )
        norm_fn = _resolve_normalizer(normalizer, gamma)
        shared = _per_group_flags(share_params, list(resolved), "share_params")
        net = _AttentionCriticNet(
            resolved,
            normalizer=norm_fn,
            hidden_dim=hidden_dim,
            n_heads=n_heads,
            input_norm=input_norm,
            share_params=shared,
            return_attention=return_attention,
            negative_slope=negative_slope,
            norm_kwargs={
                "momentum": norm_momentum,
                "track_running_stats": norm_track_running_stats,
            },
            device=device,
        )
        in_keys = []
        for spec in resolved.values():
            in_keys += [spec.obs_key, spec.action_key]
            if spec.mask_key is not None:
                in_keys.append(spec.mask_key)
        out_keys = [spec.value_key for spec in resolved.values()]
        if return_attention:
            out_keys += [spec.attention_key for spec in resolved.values()]
            out_keys += [spec.attention_reg_key for spec in resolved.values()]
        super().__init__(module=net, in_keys=in_keys, out_keys=out_keys)
        self._group_specs = resolved
        self.normalizer_name = normalizer if isinstance(normalizer, str) else "custom"
        self.gamma = float(gamma)
        self.return_attention = return_attention

    @property
    def group_specs(self) -> dict[str, AttentionCriticGroupSpec]:
        """The groups' specs with every key resolved, in attention order."""
        return dict(self._group_specs)

    @property
    def group_names(self) -> list[str]:
        """The group names, in attention order."""
        return list(self._group_specs)

    @property
    def n_agents(self) -> int:
        """The total number of agents ``N`` over all groups."""
        return self.module.n_total

    def shared_parameters(self) -> list[nn.Parameter]:
        """The parameters whose gradients MAAC scales by ``1/N``.

        Those of the key, query and value extractors and of every state-action encoder: every
        agent's Q-value depends on them.
        """
        return [p for mod in self.module.shared_modules() for p in mod.parameters()]

    def shared_parameter_names(self) -> list[str]:
        """The names (as in :meth:`named_parameters`) of :meth:`shared_parameters`."""
        names = {id(p): name for name, p in self.named_parameters()}
        return [names[id(p)] for p in self.shared_parameters()]

    @classmethod
    def from_env(
        cls,
        env,
        *,
        groups: Sequence[str] | None = None,
        obs_key: str = "observation",
        action_key: str = "action",
        mask_key: str | None = "mask",
        **kwargs,
    ) -> SparseAttentionCritic:
        """Builds the critic from a TorchRL multi-agent env's specs.

        The groups come from ``env.group_map``; each group's observation size from its
        ``(g, obs_key)`` spec and its number of actions from its ``(g, action_key)`` spec
        (``Categorical`` or ``OneHot``). A ``(g, mask_key)`` entry in the observation spec (e.g.
        ``PettingZooWrapper(use_mask=True)``) becomes the group's mask.

        Args:
            env (EnvBase): a TorchRL env with a ``group_map``.

        Keyword Args:
            groups (sequence of str, optional): a subset (and order) of the env's groups.
                Defaults to all, in ``group_map`` order.
            obs_key (str): the observation entry inside each group. Defaults to ``"observation"``.
            action_key (str): the action entry inside each group. Defaults to ``"action"``.
            mask_key (str, optional): the mask entry inside each group, used when the env
                has one. ``None`` ignores masks. Defaults to ``"mask"``.
            **kwargs: forwarded to :class:`SparseAttentionCritic`.

        Examples:
            >>> critic = SparseAttentionCritic.from_env(env)  # doctest: +SKIP
        """
        specs = group_specs_from_env(
            env, groups=groups, obs_key=obs_key, action_key=action_key, mask_key=mask_key
        )
        return cls(specs, **kwargs)


def _n_actions_from_spec(spec, group: str) -> int:
    if isinstance(spec, OneHot):
        return int(spec.shape[-1])
    if isinstance(spec, Categorical):
        return int(spec.space.n)
    raise ValueError(
        f"Group {group!r}: the action spec must be Categorical or OneHot (discrete actions), "
        f"got {type(spec).__name__}."
    )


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
        >>> specs = group_specs_from_env(env)  # doctest: +SKIP
    """
    group_map = getattr(env, "group_map", None)
    if not group_map:
        raise ValueError("The env has no group_map: is it a TorchRL multi-agent env?")
    if groups is None:
        groups = list(group_map)
    unknown = [g for g in groups if g not in group_map]
    if unknown:
        raise ValueError(f"Unknown group(s) {unknown}; the env's groups are {list(group_map)}.")
    obs_specs = env.full_observation_spec_unbatched
    action_specs = env.full_action_spec_unbatched
    specs = {}
    for g in groups:
        n_agents = len(group_map[g])
        if (g, obs_key) not in obs_specs.keys(include_nested=True):
            raise ValueError(f"Group {g!r}: the env has no observation entry {(g, obs_key)}.")
        obs_spec = obs_specs[g, obs_key]
        if len(obs_spec.shape) != 2 or obs_spec.shape[0] != n_agents:
            raise ValueError(
                f"Group {g!r}: expected a flat observation spec [n_agents={n_agents}, obs_dim], "
                f"got {tuple(obs_spec.shape)}."
            )
        if (g, action_key) not in action_specs.keys(include_nested=True):
            raise ValueError(f"Group {g!r}: the env has no action entry {(g, action_key)}.")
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


class _ReferenceLoopAttentionCritic(nn.Module):
    """A deliberately plain per-agent, per-head implementation of the same critic.

    It holds one ``nn.Linear`` per agent and per head and loops over both in Python, the way
    MAAC's reference code is written, with torch's own ``F.batch_norm`` for the input
    normalization. It exists to check (tests) and to time (benchmarks) the batched
    :class:`_AttentionCriticNet`. Build it with :meth:`from_net`, which copies every weight and
    running statistic.
    """

    def __init__(self, net: _AttentionCriticNet) -> None:
        super().__init__()
        self.specs = list(net.specs)
        self.shared = [g.shared for g in net.groups]
        self.n_heads = net.n_heads
        self.head_dim = net.head_dim
        self.slope = net.negative_slope
        self.normalizer = net.normalizer
        hidden = net.hidden_dim
        first_norm = net.groups[0].sa_norm
        self.input_norm = isinstance(first_norm, _AgentBatchNorm)
        self.track = self.input_norm and first_norm.track_running_stats
        self.momentum = first_norm.momentum if self.input_norm else 0.1
        self.eps = first_norm.eps if self.input_norm else 1e-5
        self.agents = nn.ModuleList()
        for spec, shared in zip(self.specs, self.shared):
            id_dim = spec.n_agents if shared else 0
            d, a = spec.obs_dim, spec.n_actions
            for _ in range(spec.n_agents):
                agent = nn.Module()
                agent.sa_encoder = nn.Linear(d + a + id_dim, hidden)
                agent.s_encoder = nn.Linear(d + id_dim, hidden)
                agent.q_hidden = nn.Linear(2 * hidden, hidden)
                agent.q_out = nn.Linear(hidden, a)
                track = self.track
                agent.register_buffer("sa_mean", torch.zeros(d + a) if track else None)
                agent.register_buffer("sa_var", torch.ones(d + a) if track else None)
                agent.register_buffer("s_mean", torch.zeros(d) if track else None)
                agent.register_buffer("s_var", torch.ones(d) if track else None)
                self.agents.append(agent)
        self.key_heads = nn.ModuleList(
            nn.Linear(hidden, self.head_dim, bias=False) for _ in range(self.n_heads)
        )
        self.query_heads = nn.ModuleList(
            nn.Linear(hidden, self.head_dim, bias=False) for _ in range(self.n_heads)
        )
        self.value_heads = nn.ModuleList(
            nn.Linear(hidden, self.head_dim) for _ in range(self.n_heads)
        )

    @classmethod
    def from_net(cls, net: _AttentionCriticNet) -> _ReferenceLoopAttentionCritic:
        """A loop implementation holding copies of ``net``'s parameters and statistics."""
        ref = cls(net)
        ref.load_from(net)
        ref.train(net.training)
        return ref

    @torch.no_grad()
    def load_from(self, net: _AttentionCriticNet) -> None:
        """Copies every parameter and running statistic of ``net`` into this module."""
        i = 0
        for group in net.groups:
            for k in range(group.n_agents):
                agent = self.agents[i]
                i += 1
                w = 0 if group.shared else k
                for name in ("sa_encoder", "s_encoder", "q_hidden", "q_out"):
                    src, dst = getattr(group, name), getattr(agent, name)
                    dst.weight.copy_(src.weight[w].T)
                    dst.bias.copy_(src.bias[w, 0])
                if self.track:
                    agent.sa_mean.copy_(group.sa_norm.running_mean[k])
                    agent.sa_var.copy_(group.sa_norm.running_var[k])
                    agent.s_mean.copy_(group.s_norm.running_mean[k])
                    agent.s_var.copy_(group.s_norm.running_var[k])
        dh = self.head_dim
        for h in range(self.n_heads):
            rows = slice(h * dh, (h + 1) * dh)
            self.key_heads[h].weight.copy_(net.key.weight[rows])
            self.query_heads[h].weight.copy_(net.query.weight[rows])
            self.value_heads[h].weight.copy_(net.value.weight[rows])
            self.value_heads[h].bias.copy_(net.value.bias[rows])

    def _norm(self, x, mean, var, present):
        """Torch's batch norm on one agent's ``[M, d]`` inputs, over its present rows only."""
        if not self.input_norm:
            return x
        if self.track and not self.training:
            return F.batch_norm(x, mean, var, training=False, eps=self.eps)
        rows = x if present is None else x[present]
        if self.track and rows.shape[0] < 2:
            return F.batch_norm(x, mean, var, training=False, eps=self.eps)
        # torch's layer on the present rows updates the running statistics; the rows of absent
        # samples are normalized with the same statistics.
        F.batch_norm(rows, mean, var, training=True, momentum=self.momentum, eps=self.eps)
        mu = rows.mean(0)
        sigma2 = rows.var(0, unbiased=False)
        return (x - mu) / torch.sqrt(sigma2 + self.eps)

    def compute(self, observations, actions, masks=None):
        """Same inputs and outputs as :meth:`_AttentionCriticNet.compute`."""
        if masks is None:
            masks = [None] * len(self.specs)
        batch_shape = observations[0].shape[:-2]
        obs_l, act_l, present_l, mask_l, id_l = [], [], [], [], []
        for spec, shared, obs, action, mask in zip(
            self.specs, self.shared, observations, actions, masks
        ):
            one_hot = _action_one_hot(action, obs, "reference", spec.n_actions)
            obs2 = obs.reshape(-1, spec.n_agents, spec.obs_dim)
            act2 = one_hot.reshape(-1, spec.n_agents, spec.n_actions)
            m = obs2.shape[0]
            for k in range(spec.n_agents):
                obs_l.append(obs2[:, k])
                act_l.append(act2[:, k])
                if mask is None:
                    mask_l.append(None)
                    present_l.append(torch.ones(m, dtype=torch.bool))
                else:
                    mask_l.append(mask.reshape(m, spec.n_agents)[:, k].bool())
                    present_l.append(mask_l[-1])
                agent_id = None
                if shared:
                    agent_id = torch.zeros(m, spec.n_agents, dtype=obs.dtype)
                    agent_id[:, k] = 1.0
                id_l.append(agent_id)
        n_total = len(obs_l)

        def with_id(x, agent_id):
            return x if agent_id is None else torch.cat([x, agent_id], dim=-1)

        e, s = [], []
        for i, agent in enumerate(self.agents):
            sa = torch.cat([obs_l[i], act_l[i]], -1)
            sa = self._norm(sa, agent.sa_mean, agent.sa_var, mask_l[i])
            so = self._norm(obs_l[i], agent.s_mean, agent.s_var, mask_l[i])
            e.append(F.leaky_relu(agent.sa_encoder(with_id(sa, id_l[i])), self.slope))
            s.append(F.leaky_relu(agent.s_encoder(with_id(so, id_l[i])), self.slope))

        m = e[0].shape[0]
        keys = [[self.key_heads[h](e[j]) for j in range(n_total)] for h in range(self.n_heads)]
        vals = [
            [F.leaky_relu(self.value_heads[h](e[j]), self.slope) for j in range(n_total)]
            for h in range(self.n_heads)
        ]
        q_rows, attn_rows, reg_rows = [], [], []
        for i, agent in enumerate(self.agents):
            others = [j for j in range(n_total) if j != i]
            head_out, head_w, reg = [], [], e[0].new_zeros(m)
            for h in range(self.n_heads):
                full = e[0].new_zeros(m, n_total)
                if not others:
                    head_out.append(e[0].new_zeros(m, self.head_dim))
                    head_w.append(full)
                    continue
                query = self.query_heads[h](s[i])
                k_o = torch.stack([keys[h][j] for j in others], dim=1)  # [M, N-1, dh]
                v_o = torch.stack([vals[h][j] for j in others], dim=1)
                ok = torch.stack([present_l[j] for j in others], dim=1)  # [M, N-1]
                logit = (k_o * query.unsqueeze(1)).sum(-1)
                w = self.normalizer(logit / math.sqrt(self.head_dim), dim=-1, mask=ok)
                head_out.append((w.unsqueeze(-1) * v_o).sum(1))
                okf = ok.to(logit.dtype)
                reg = reg + (logit.square() * okf).sum(-1) / okf.sum(-1).clamp_min(1.0)
                full[:, others] = w
                head_w.append(full)
            x = torch.cat(head_out, dim=-1)
            hid = F.leaky_relu(agent.q_hidden(torch.cat([s[i], x], -1)), self.slope)
            q_rows.append(agent.q_out(hid))
            attn_rows.append(torch.stack(head_w, dim=1))
            reg_rows.append(reg)

        values, attentions, regs = [], [], []
        i = 0
        lead = tuple(batch_shape)
        for spec in self.specs:
            n = spec.n_agents
            values.append(torch.stack(q_rows[i : i + n], 1).reshape(*lead, n, spec.n_actions))
            attentions.append(
                torch.stack(attn_rows[i : i + n], 1).reshape(*lead, n, self.n_heads, n_total)
            )
            regs.append(torch.stack(reg_rows[i : i + n], 1).reshape(*lead, n))
            i += n
        return values, attentions, regs

    forward = compute
