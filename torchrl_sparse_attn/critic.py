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

import contextlib
import math
from collections.abc import Callable, Mapping, Sequence

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torch.nn import functional as F

from torchrl_sparse_attn.fused import (
    FUSED_OPTIONS,
    attention_chain,
    blocked,
    products,
    resolve_route,
)
from torchrl_sparse_attn.fused._reference import NORMALIZERS as _FUSABLE
from torchrl_sparse_attn.gamma import LearnedGamma
from torchrl_sparse_attn.layers import (
    StackedLinear,
    action_one_hot,
    encode_observations,
    encoder_features,
    make_input_norm,
    per_group_flags,
)
from torchrl_sparse_attn.normalizers import make_normalizer, normalizer_spec
from torchrl_sparse_attn.specs import AttentionCriticGroupSpec, group_specs_from_env

__all__ = ["AttentionCriticGroupSpec", "SparseAttentionCritic", "group_specs_from_env"]

Normalizer = Callable[..., torch.Tensor]


def _resolve_normalizer(
    normalizer: str | Normalizer, gamma: float, normalizer_kwargs: Mapping | None
) -> Normalizer:
    if isinstance(gamma, bool) or not isinstance(gamma, (int, float)) or not gamma > 0:
        raise ValueError(f"gamma must be a positive number, got {gamma!r}")
    kwargs = dict(normalizer_kwargs or {})
    if callable(normalizer):
        if kwargs:
            raise ValueError(
                f"normalizer_kwargs {sorted(kwargs)} given with a callable normalizer: bind "
                "them into the callable instead"
            )
        return normalizer
    # The registry owns the list of names and each normalizer's keyword arguments (it
    # rejects unknown names and arguments with the valid ones); gamma goes to those that take it.
    if "gamma" in normalizer_spec(normalizer).params:
        kwargs.setdefault("gamma", float(gamma))
    return make_normalizer(normalizer, **kwargs)


def _fusable_name(normalizer: Normalizer) -> str | None:
    """The fused chain's name for a built-in normalizer of the registry, else ``None``."""
    fn = getattr(normalizer, "_fn", None)
    for name, ref in _FUSABLE.items():
        if fn is ref:
            return name
    return None


def _check_obs(obs: torch.Tensor, group: str, n_agents: int, obs_dim: int) -> None:
    if obs.ndim < 2 or tuple(obs.shape[-2:]) != (n_agents, obs_dim):
        raise ValueError(
            f"Group {group!r}: expected observations of shape [*B, {n_agents}, {obs_dim}], "
            f"got {tuple(obs.shape)}"
        )
    if not obs.is_floating_point():
        raise ValueError(f"Group {group!r}: observations must be floating point, got {obs.dtype}")


def _continuous_action(
    action: torch.Tensor, obs: torch.Tensor, group: str, dims: int
) -> torch.Tensor:
    """A continuous group's actions ``[*B, n, dims]`` as floats in ``obs``'s dtype."""
    if tuple(action.shape) != (*obs.shape[:-1], dims) or not action.is_floating_point():
        raise ValueError(
            f"Group {group!r}: expected continuous actions of shape [*B, n_agents, dims] = "
            f"{(*obs.shape[:-1], dims)} (floating point), got {tuple(action.shape)} "
            f"{action.dtype}"
        )
    return action.to(obs.dtype)


def _check_mask(mask: torch.Tensor, obs: torch.Tensor, group: str) -> torch.Tensor:
    if mask.shape == (*obs.shape[:-1], 1):
        mask = mask.squeeze(-1)
    if mask.shape != obs.shape[:-1]:
        raise ValueError(
            f"Group {group!r}: expected a mask of shape [*B, n_agents] = {tuple(obs.shape[:-1])}, "
            f"got {tuple(mask.shape)}"
        )
    return mask.to(torch.bool)


def _agent_major_linear(layer: nn.Linear, x: torch.Tensor) -> torch.Tensor:
    """``layer(x)`` for ``x [N, M, in]`` through ``torch.matmul`` (one mm over N·M rows),
    whose result is no view of it: an in-place activation on ``nn.Linear``'s 3-D output
    costs a CopySlices (a clone and a copy of the gradient) in the backward."""
    out = torch.matmul(x, layer.weight.t())
    return out if layer.bias is None else out.add_(layer.bias)


class _GroupCriticNet(nn.Module):
    """The per-agent parts of MAAC's critic for one group: input norms, encoders and Q head.

    A continuous group's Q head reads the agent's own state-action encoding instead of its
    state encoding and outputs one value, ``Q_i(o, a)``.
    """

    def __init__(
        self,
        spec: AttentionCriticGroupSpec,
        *,
        hidden_dim: int,
        shared: bool,
        input_norm: bool,
        norm_kwargs: dict,
        device: torch.device | str | None,
        encoder: nn.Module | None = None,
        group: str = "",
    ) -> None:
        super().__init__()
        n, a = spec.n_agents, spec.n_actions
        d = encoder_features(encoder, spec.obs_dim, group)
        self.n_agents = n
        self.obs_dim = d
        self.n_actions = a
        self.shared = shared
        self.continuous = bool(spec.continuous)
        self.encoder = encoder.to(device) if encoder is not None else None
        # A shared network needs to know which agent it is computing for: the agent's one-hot
        # index is appended to its (normalized) inputs.
        id_dim = n if shared else 0
        self.sa_norm = make_input_norm(input_norm, n, d + a, device=device, **norm_kwargs)
        self.sa_encoder = StackedLinear(
            n, d + a + id_dim, hidden_dim, shared=shared, agent_id=shared, device=device
        )
        self.s_norm = make_input_norm(input_norm, n, d, device=device, **norm_kwargs)
        self.s_encoder = StackedLinear(
            n, d + id_dim, hidden_dim, shared=shared, agent_id=shared, device=device
        )
        self.q_hidden = StackedLinear(n, 2 * hidden_dim, hidden_dim, shared=shared, device=device)
        self.q_out = StackedLinear(
            n, hidden_dim, 1 if self.continuous else a, shared=shared, device=device
        )

    def encode(
        self,
        obs: torch.Tensor,
        action: torch.Tensor,
        present: torch.Tensor | None,
        slope: float,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Agent-major ``obs [n, M, d]``, ``action [n, M, A]`` -> ``(e, s)``, each ``[n, M, h]``.

        ``e`` feeds the keys and values (and a continuous group's Q head), ``s`` the query.
        """
        e, s, _ = self.encode_split(obs, action, present, slope, split_own=False)
        return e, s

    def encode_split(
        self,
        obs: torch.Tensor,
        action: torch.Tensor,
        present: torch.Tensor | None,
        slope: float,
        split_own: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(e, s, e_own)``: :meth:`encode`'s, and a continuous group's Q head input.

        ``e_own`` is ``e`` itself, or with ``split_own`` a second pass of the same encoder
        whose input keeps its graph while ``e``'s is detached: the actions then reach an
        agent's own Q only, not the other agents' through their attention.
        """
        obs = encode_observations(self.encoder, obs)
        # a shared encoder appends the agent's index itself (StackedLinear's agent_id)
        sa = self.sa_norm(torch.cat([obs, action], dim=-1), present)
        s = self.s_norm(obs, present)
        # In place: a matmul's backward does not need its output, only the activation does.
        e = F.leaky_relu_(self.sa_encoder(sa.detach() if split_own else sa), slope)
        s = F.leaky_relu_(self.s_encoder(s), slope)
        e_own = F.leaky_relu_(self.sa_encoder(sa), slope) if split_own else e
        return e, s, e_own

    def q_values(
        self, s: torch.Tensor, x: torch.Tensor, slope: float, own: torch.Tensor | None = None
    ) -> torch.Tensor:
        # q_hidden(s ‖ x) without materializing the concatenation; a continuous group's
        # Q_i(o, a) reads its own state-action encoding
        h = F.leaky_relu_(self.q_hidden(own if self.continuous else s, x), slope)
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
        learned_gamma: LearnedGamma | None = None,
        fused: str = "off",
        obs_encoders: Mapping[str, nn.Module] | None = None,
    ) -> None:
        super().__init__()
        if fused not in FUSED_OPTIONS:
            raise ValueError(f"fused={fused!r} is unknown: expected one of {list(FUSED_OPTIONS)}")
        self.fused = fused
        self.fused_normalizer = _fusable_name(normalizer)
        # γ for the fused routes, [heads] on the logits' device, updated in place by
        # SparseAttentionCritic.set_gamma (a plain attribute, as scheduled_gamma: online and
        # target critic read the same one, and a CUDA graph sees each new value).
        self._gamma_t: torch.Tensor | None = None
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
        # γ of a γ-normalizer over training: learned per head (a parameter of the critic, so
        # the target critic keeps its own Polyak-averaged copy) or set from a schedule by the
        # trainer (a plain attribute: online and target critic use the current value).
        self.learned_gamma = learned_gamma
        self._scheduled_gamma: float | None = None
        # set by SparseAttentionCritic.own_action_gradients(): actions reach their own Q only
        self.own_action_grad = False
        encoders = dict(obs_encoders or {})
        self.groups = nn.ModuleList(
            _GroupCriticNet(
                spec,
                hidden_dim=hidden_dim,
                shared=shared,
                input_norm=input_norm,
                norm_kwargs=norm_kwargs,
                device=device,
                encoder=encoders.get(name),
                group=name,
            )
            for name, spec, shared in zip(self.group_names, self.specs, share_params)
        )
        # All heads side by side in one layer each: MAAC's per-head extractors are independent
        # linear maps of the same input, so concatenating their outputs is the same function.
        self.query = nn.Linear(hidden_dim, hidden_dim, bias=False, device=device)
        self.key = nn.Linear(hidden_dim, hidden_dim, bias=False, device=device)
        self.value = nn.Linear(hidden_dim, hidden_dim, device=device)

    def _gamma_override(self) -> dict:
        """γ for this call when it is learned (``[heads, 1, 1]``) or scheduled (a float)."""
        if self.learned_gamma is not None:
            return {"gamma": self.learned_gamma()[:, None, None]}
        if self.scheduled_gamma is not None:
            return {"gamma": self.scheduled_gamma}
        return {}

    def _fused_gamma(self, like: torch.Tensor) -> torch.Tensor | float | None:
        """γ of the fused routes: the learned ``[heads]`` (with its graph), or ``[heads]`` on
        ``like``'s device holding the scheduled or fixed value."""
        if self.fused_normalizer != "sparsemax":
            return None
        if self.learned_gamma is not None:
            return self.learned_gamma()
        value = self.scheduled_gamma
        if value is None:
            value = float(self.normalizer.params["gamma"])
        g = self._gamma_t
        if g is None or g.device != like.device or g.dtype != like.dtype:
            g = torch.full((self.n_heads,), value, dtype=like.dtype, device=like.device)
            self._gamma_t = g
        return g

    @property
    def scheduled_gamma(self) -> float | None:
        """The scheduled γ (``None``: the normalizer's own), set by the trainer."""
        return self._scheduled_gamma

    @scheduled_gamma.setter
    def scheduled_gamma(self, value: float | None) -> None:
        self._scheduled_gamma = None if value is None else float(value)
        if self._gamma_t is not None:  # in place: a captured CUDA graph reads the new value
            fixed = self.normalizer.params.get("gamma", 1.0)
            self._gamma_t.fill_(float(fixed) if value is None else float(value))

    def set_scheduled_gamma(self, value: float) -> None:
        """The scheduled γ from now on (also written into the fused routes' γ tensor)."""
        self.scheduled_gamma = value

    def attention_route(self, device, dtype) -> str:
        """The route the attention chain takes for logits of ``device`` and ``dtype`` (see
        :func:`torchrl_sparse_attn.fused.resolve_route`); ``"reference"`` is today's path."""
        if self.fused_normalizer is None:
            return "reference"
        return resolve_route(self.fused, device, dtype, self.fused_normalizer)

    def shared_modules(self) -> list[nn.Module]:
        """The modules MAAC scales by 1/N: attention extractors and state-action encoders."""
        return [self.key, self.query, self.value] + [g.sa_encoder for g in self.groups]

    def _split_inputs(self, inputs: Sequence[torch.Tensor]):
        per_group = 2
        expected = sum(per_group + int(m) for m in self.has_mask)
        if len(inputs) != expected:
            raise ValueError(f"Expected {expected} input tensors, got {len(inputs)}")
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

    def _present(self, presence, m: int, device) -> torch.Tensor | None:
        """``[M, N]`` boolean, which agents are present (``None``: all of them)."""
        if not any(p is not None for p in presence):
            return None
        return torch.cat(
            [
                p if p is not None else torch.ones(m, n, dtype=torch.bool, device=device)
                for p, n in zip(presence, self.n_agents)
            ],
            dim=-1,
        )

    def _allowed(self, present: torch.Tensor | None, m: int, device) -> torch.Tensor:
        """``[M, H, N, N]`` boolean: whom each agent may attend (not itself, nobody absent)."""
        n_total = self.n_total
        allowed = ~torch.eye(n_total, dtype=torch.bool, device=device)
        if present is not None:
            allowed = allowed & present[:, None, None, :]
        else:
            allowed = allowed.expand(1, 1, n_total, n_total)
        return allowed.expand(m, self.n_heads, n_total, n_total)

    def _attend(self, q, k, v, present) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Agent-major ``q, k, v`` ``[N, M, H·dh]`` -> the weights ``[M, H, N, N]``, the attended
        values ``[N, M, H·dh]`` and MAAC's regularizer ``[M, N]``.

        The chain from the logits to the weights and the regularizer is one call of a fused
        route where one applies (:meth:`attention_route`), else today's op-by-op path.
        """
        n_total, m = q.shape[0], q.shape[1]
        n_heads, head_dim = self.n_heads, self.head_dim

        def heads(t: torch.Tensor) -> torch.Tensor:  # [N, M, H*dh] -> [M, H, N, dh]
            return t.reshape(n_total, m, n_heads, head_dim).permute(1, 2, 0, 3)

        # the C++ route at small N also takes both products on the agent-major tensors, and at
        # large N the whole attention a few samples at a time (not under autocast, where the
        # matmul's dtype decides the route)
        route = self.attention_route(q.device, q.dtype)
        own_products = route == "cpp" and not torch.is_autocast_enabled(q.device.type)
        if own_products and n_total >= blocked.MIN_AGENTS:
            weights, x, reg_rows = blocked.attention(
                q,
                k,
                v,
                heads=n_heads,
                normalizer=self.fused_normalizer,
                gamma=self._fused_gamma(q),
                present=present,
            )
            return weights, x, reg_rows.sum(1)
        agent_major = own_products and n_total <= products.MAX_AGENTS
        if agent_major:
            logits = products.pair_dots(q, k, n_heads)  # [M, H, N(query), N(key)], unscaled
        else:
            logits = heads(q) @ heads(k).transpose(-1, -2)
            route = self.attention_route(logits.device, logits.dtype)
        if route != "reference":
            weights, reg_rows = attention_chain(
                logits,
                present,
                normalizer=self.fused_normalizer,
                gamma=self._fused_gamma(logits),
                head_dim=head_dim,
                route=route,
            )
            reg_all = reg_rows.sum(1)  # [M, N]
        else:
            allowed = self._allowed(present, m, logits.device)
            weights = self.normalizer(
                logits / math.sqrt(head_dim), dim=-1, mask=allowed, **self._gamma_override()
            )
            # float32 at least: under bf16 autocast the logits are bf16 (a loss term is taken)
            logits_f = logits if logits.dtype == torch.float64 else logits.float()
            allowed_f = allowed.to(logits_f.dtype)
            n_valid = allowed_f.sum(-1).clamp_min(1.0)
            # MAAC's regularizer: per head, the mean squared raw logit over the attended agents.
            reg_all = ((logits_f.square() * allowed_f).sum(-1) / n_valid).sum(1)  # [M, N]
        if agent_major:
            return weights, products.weighted_sum(weights, v), reg_all
        x = weights @ heads(v)  # [M, H, N, dh]
        return weights, x.permute(2, 0, 1, 3).reshape(n_total, m, n_heads * head_dim), reg_all

    def compute(
        self,
        observations: Sequence[torch.Tensor],
        actions: Sequence[torch.Tensor],
        masks: Sequence[torch.Tensor | None] | None = None,
    ) -> tuple[list[torch.Tensor], list[torch.Tensor], list[torch.Tensor]]:
        """Q-values, attention weights and attention regularizers of every group.

        Args:
            observations: per group, ``[*B, n_g, obs_dim_g]``.
            actions: per group, categorical ``[*B, n_g]`` or one-hot ``[*B, n_g, A_g]``; a
                continuous group's ``[*B, n_g, A_g]`` real vectors.
            masks: per group, ``None`` or boolean ``[*B, n_g]`` (``True`` = present).

        Returns:
            ``(values, attentions, regs)``: per group ``[*B, n_g, A_g]`` (a continuous
            group: ``[*B, n_g, 1]``), ``[*B, n_g, n_heads, N]`` and ``[*B, n_g]``.
        """
        if masks is None:
            masks = [None] * len(self.specs)
        if not (len(observations) == len(actions) == len(masks) == len(self.specs)):
            raise ValueError(
                f"Expected one observation, action and mask entry for each of the "
                f"{len(self.specs)} groups {self.group_names}"
            )
        batch_shape = None
        enc_e, enc_s, enc_own, presence = [], [], [], []
        split = self.own_action_grad and torch.is_grad_enabled()
        for name, spec, net, obs, action, mask in zip(
            self.group_names, self.specs, self.groups, observations, actions, masks
        ):
            _check_obs(obs, name, spec.n_agents, spec.obs_dim)
            if batch_shape is None:
                batch_shape = obs.shape[:-2]
            elif obs.shape[:-2] != batch_shape:
                raise ValueError(
                    f"Group {name!r}: batch shape {tuple(obs.shape[:-2])} differs from the "
                    f"first group's {tuple(batch_shape)}"
                )
            if spec.continuous:
                one_hot = _continuous_action(action, obs, name, spec.n_actions)
            else:
                one_hot = action_one_hot(action, obs, name, spec.n_actions)
            # Agent-major [n, M, d] so that every per-agent layer is one bmm over agents.
            obs_am = obs.reshape(-1, spec.n_agents, spec.obs_dim).transpose(0, 1)
            act_am = one_hot.reshape(-1, spec.n_agents, spec.n_actions).transpose(0, 1)
            present = None
            if mask is not None:
                present = _check_mask(mask, obs, name).reshape(-1, spec.n_agents)
            presence.append(present)
            e, s, e_own = net.encode_split(
                obs_am,
                act_am,
                None if present is None else present.T,
                self.negative_slope,
                split_own=split and spec.continuous,
            )
            enc_e.append(e)
            enc_s.append(s)
            enc_own.append(e_own)

        e_all = enc_e[0] if len(enc_e) == 1 else torch.cat(enc_e, dim=0)  # [N, M, hidden]
        s_all = enc_s[0] if len(enc_s) == 1 else torch.cat(enc_s, dim=0)
        m = e_all.shape[1]

        q = _agent_major_linear(self.query, s_all)
        k = _agent_major_linear(self.key, e_all)
        v = F.leaky_relu_(_agent_major_linear(self.value, e_all), self.negative_slope)
        present = self._present(presence, m, e_all.device)
        weights, x, reg_all = self._attend(q, k, v, present)

        values, attentions, regs = [], [], []
        lead = tuple(batch_shape)
        offsets = [0]
        for n in self.n_agents:
            offsets.append(offsets[-1] + n)
        attn_all = weights.transpose(1, 2)  # [M, N(query), H, N(key)]
        # split rather than slicing: the backward of a slice zero-fills a full-size gradient
        # per group, split's backward is one cat.
        x_groups = x.split(self.n_agents, dim=0)
        for net, s_g, x_g, own_g, lo, hi in zip(
            self.groups, enc_s, x_groups, enc_own, offsets[:-1], offsets[1:]
        ):
            n = hi - lo
            qv = net.q_values(s_g, x_g, self.negative_slope, own_g)  # [n, M, A] (or [n, M, 1])
            values.append(qv.transpose(0, 1).reshape(*lead, n, qv.shape[-1]))
            attentions.append(attn_all[:, lo:hi].reshape(*lead, n, self.n_heads, self.n_total))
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

    **Action-input mode** (groups with ``continuous=True``, e.g. an env's ``Bounded`` action
    specs): the action ``a_i`` is a real vector and the critic writes one value per agent,

    .. math:: Q_i(o, a) = \mathrm{head}_i(e_i \Vert x_i),

    the Q head reading agent ``i``'s own state-action encoding ``e_i`` (the same encoder as its
    keys and values) with the attended ``x_i`` of the others' ``(o_j, a_j)``; the query stays
    the state encoding ``s_i``. ``Q_i`` depends on ``a_i`` through ``e_i`` and on each ``a_j``
    only through the attention, with the same normalizers, γ schedules and learned γ. Inside
    :meth:`own_action_gradients` the keys and values are computed from detached inputs and
    ``e_i`` from attached ones (two encoder passes): the gradient of ``Σ_i Q_i`` with respect
    to ``a_i`` then comes from ``Q_i`` alone, as a reparameterized policy gradient needs.

    **Observation encoders**: ``obs_encoders={group: module}`` runs each agent's (flat)
    observation through the group's module (shared by its agents, e.g. a convolution over an
    image, :class:`~torchrl_sparse_attn.encoders.ConvEncoder`) before the input norms; the
    module maps ``[M, obs_dim]`` to ``[M, module.out_features]``.

    The forward pass has no Python loop over agents or heads: per-agent layers are one batched
    matmul per group and the attention is one batched matmul over all agents. It is safe under
    ``torch.vmap`` (no ``.item()``, no data-dependent shapes), as TorchRL losses require.

    Args:
        group_specs (Mapping[str, AttentionCriticGroupSpec]): group name -> sizes and keys, in
            the order the agents are laid out in the attention's last dimension.

    Keyword Args:
        normalizer (str or callable): a name of the normalizer registry
            (:func:`torchrl_sparse_attn.normalizers.normalizer_names`: ``"softmax"``,
            ``"sparsemax"`` for γ-sparsemax, ``"entmax15"``, and any registered with
            :func:`~torchrl_sparse_attn.normalizers.register_normalizer`), built with
            :func:`~torchrl_sparse_attn.normalizers.make_normalizer`; or any callable
            ``f(z, dim=-1, mask=None)``. Defaults to ``"softmax"``.
        gamma (float): γ of γ-sparsemax, > 0 (smaller is sparser), passed to every registered
            normalizer that declares a ``gamma`` parameter. Defaults to ``1.0``.
        normalizer_kwargs (Mapping, optional): further keyword arguments of a registered
            normalizer (checked against the ones it declares). Defaults to ``None``.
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
        learn_gamma (bool): learn one γ per head (as ``log γ``, starting at ``gamma``) through
            the critic loss; needs a normalizer with a ``gamma``. Defaults to ``False``.
        obs_encoders (Mapping[str, nn.Module], optional): group -> observation encoder (see
            above); groups without one read their observations as they are. Defaults to
            ``None``.
        gamma_min (float): the smallest learned γ. Defaults to ``1e-3``.
        gamma_max (float): the largest learned γ. Defaults to ``10.0``.
        fused (str): the attention chain from the logits to the weights and the regularizer
            (scale, masks, normalizer, squares, and their backward) in one fused call:
            ``"auto"`` (the C++ extension on CPU, compiled on first use, Triton on CUDA; today's
            path where neither can run), ``"cpp"``, ``"compile"`` (``torch.compile``),
            ``"triton"``, or ``"off"`` (today's op-by-op path). Only the built-in normalizers
            (softmax, sparsemax, entmax15) are fused; every route equals today's path to
            float rounding (:mod:`torchrl_sparse_attn.fused`). Defaults to ``"off"``.
        device (torch.device, optional): where the parameters are created. Defaults to ``None``.

    Keys:
        Reads, per group ``g``: ``obs_key`` ``[*B, n_g, obs_dim_g]``; ``action_key`` as integer
        indices ``[*B, n_g]`` or one-hot ``[*B, n_g, A_g]``; ``mask_key`` ``[*B, n_g]`` if set.
        Writes ``value_key`` ``[*B, n_g, A_g]`` and, with ``return_attention=True``,
        ``attention_key`` ``[*B, n_g, n_heads, N]`` (rows sum to 1 over the attended agents,
        exactly 0 on the agent itself and on absent agents; columns in group order) and
        ``attention_reg_key`` ``[*B, n_g]`` (a continuous group writes ``Q_i(o, a)``
        ``[*B, n_g, 1]`` under its ``value_key``): for each agent, the sum over heads of the
        mean over its attended agents of the squared unscaled logit ``q_i · k_j``. MAAC's critic
        loss adds ``1e-3`` times it, averaged over the batch and summed over agents. The rows of
        absent agents are computed like any other (from their own inputs); the loss should mask
        them.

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

        The action-input mode, for continuous actions:

        >>> cont = SparseAttentionCritic(
        ...     {"agents": AttentionCriticGroupSpec(3, 6, 2, continuous=True)}, hidden_dim=16)
        >>> td = TensorDict({"agents": {"observation": torch.randn(8, 3, 6),
        ...                             "action": torch.rand(8, 3, 2)}}, batch_size=[8])
        >>> cont(td)["agents", "state_action_value"].shape
        torch.Size([8, 3, 1])
    """

    def __init__(
        self,
        group_specs: Mapping[str, AttentionCriticGroupSpec],
        *,
        normalizer: str | Normalizer = "softmax",
        gamma: float = 1.0,
        normalizer_kwargs: Mapping | None = None,
        hidden_dim: int = 128,
        n_heads: int = 4,
        input_norm: bool = True,
        share_params: bool | Mapping[str, bool] = False,
        return_attention: bool = False,
        negative_slope: float = 0.01,
        norm_momentum: float = 0.1,
        norm_track_running_stats: bool = True,
        learn_gamma: bool = False,
        gamma_min: float = 1e-3,
        gamma_max: float = 10.0,
        fused: str = "off",
        obs_encoders: Mapping[str, nn.Module] | None = None,
        device: torch.device | str | None = None,
    ) -> None:
        if not isinstance(group_specs, Mapping) or not group_specs:
            raise ValueError("group_specs must be a non-empty mapping of group name -> spec")
        unknown = sorted(set(obs_encoders or {}) - set(group_specs))
        if unknown:
            raise ValueError(
                f"obs_encoders names unknown group(s) {unknown}; the groups are {list(group_specs)}"
            )
        resolved = {}
        for name, spec in group_specs.items():
            if not isinstance(spec, AttentionCriticGroupSpec):
                raise TypeError(
                    f"group_specs[{name!r}] must be an AttentionCriticGroupSpec, got {type(spec)}"
                )
            resolved[name] = spec.resolve(name)
        if hidden_dim < 1 or n_heads < 1 or hidden_dim % n_heads:
            raise ValueError(
                f"hidden_dim ({hidden_dim}) must be a positive multiple of n_heads ({n_heads})"
            )
        norm_fn = _resolve_normalizer(normalizer, gamma, normalizer_kwargs)
        takes_gamma = "gamma" in getattr(norm_fn, "params", {})
        learned = None
        if learn_gamma:
            if not takes_gamma:
                raise ValueError(
                    f"learn_gamma=True needs a normalizer with a gamma (sparsemax), got "
                    f"{normalizer!r}"
                )
            learned = LearnedGamma(n_heads, gamma, gamma_min, gamma_max).to(device)
        shared = per_group_flags(share_params, list(resolved), "share_params")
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
            learned_gamma=learned,
            fused=fused,
            obs_encoders=obs_encoders,
        )
        self._takes_gamma = takes_gamma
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
    def continuous(self) -> bool:
        """Whether the critic is in action-input mode (its groups' actions are continuous)."""
        return any(spec.continuous for spec in self._group_specs.values())

    @contextlib.contextmanager
    def own_action_gradients(self):
        """Within it, each agent's action reaches only its own ``Q_i`` through the graph.

        The keys and values are computed from detached state-action inputs and each agent's
        own encoding ``e_i`` from attached ones, so ``∂(Σ_j Q_j) / ∂a_i = ∂Q_i / ∂a_i``: the
        reparameterized policy update of continuous groups. Values are unchanged.

        Examples:
            >>> import torch
            >>> spec = AttentionCriticGroupSpec(3, 4, 2, continuous=True)
            >>> critic = SparseAttentionCritic({"a": spec}, hidden_dim=8, input_norm=False)
            >>> obs, act = torch.randn(5, 3, 4), torch.rand(5, 3, 2, requires_grad=True)
            >>> with critic.own_action_gradients():
            ...     (q,), _, _ = critic.module.compute([obs], [act])
            >>> q[:, 0].sum().backward()  # agent 0's Q only
            >>> bool((act.grad[:, 1:] == 0).all()), bool((act.grad[:, 0] != 0).any())
            (True, True)
        """
        net = self.module
        before = net.own_action_grad
        net.own_action_grad = True
        try:
            yield self
        finally:
            net.own_action_grad = before

    @property
    def learns_gamma(self) -> bool:
        """Whether γ is a learned parameter per head (``learn_gamma=True``)."""
        return self.module.learned_gamma is not None

    def set_gamma(self, gamma: float) -> None:
        """Use ``gamma`` from now on (a γ schedule's value); online and target critic alike.

        Raises:
            ValueError: the normalizer takes no gamma, γ is learned, or ``gamma`` is not > 0.
        """
        if not self._takes_gamma:
            raise ValueError(f"the {self.normalizer_name!r} normalizer takes no gamma")
        if self.learns_gamma:
            raise ValueError("gamma is learned (learn_gamma=True): it cannot be set")
        if isinstance(gamma, bool) or not isinstance(gamma, (int, float)) or not gamma > 0:
            raise ValueError(f"gamma must be a positive number, got {gamma!r}")
        self.module.set_scheduled_gamma(gamma)

    def current_gamma(self) -> torch.Tensor | None:
        """``[heads]`` γ in use now (learned, scheduled or fixed), or None without a gamma."""
        if not self._takes_gamma:
            return None
        if self.learns_gamma:
            return self.module.learned_gamma().detach().clone()
        value = self.module.scheduled_gamma
        if value is None:
            value = float(self.module.normalizer.params["gamma"])
        return torch.full((self.module.n_heads,), value)

    def gamma_parameters(self) -> list[nn.Parameter]:
        """The learned ``log γ`` (empty unless ``learn_gamma=True``)."""
        return [] if not self.learns_gamma else [self.module.learned_gamma.log_gamma]

    def project_gamma_(self) -> None:
        """Keep a learned γ inside its bounds (after each optimizer step)."""
        if self.learns_gamma:
            self.module.learned_gamma.project_()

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
        (``Categorical`` or ``OneHot``; a ``Bounded`` float spec makes the group continuous,
        the critic's action-input mode). A ``(g, mask_key)`` entry in the observation spec (e.g.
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
            >>> from torchrl_sparse_attn.testing import make_random_teams_env
            >>> critic = SparseAttentionCritic.from_env(make_random_teams_env(), hidden_dim=16)
            >>> critic.group_names, critic.n_agents
            (['scout', 'base'], 3)
        """
        specs = group_specs_from_env(
            env, groups=groups, obs_key=obs_key, action_key=action_key, mask_key=mask_key
        )
        return cls(specs, **kwargs)
