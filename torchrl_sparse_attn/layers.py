"""Layers shared by the critic and the actor: per-agent linear maps and input normalization.

Every layer works on *agent-major* inputs ``[n_agents, M, features]`` (``M`` = all leading batch
dimensions flattened), so that one batched matmul covers every agent: MAAC's per-agent networks
without a Python loop over agents.

Example:
    >>> import torch
    >>> layer = StackedLinear(3, 5, 2, shared=False)
    >>> layer(torch.randn(3, 7, 5)).shape
    torch.Size([3, 7, 2])
    >>> append_agent_id(torch.zeros(3, 7, 5)).shape  # a shared network is told which agent it is
    torch.Size([3, 7, 8])
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
from torch import nn

__all__ = [
    "AgentBatchNorm",
    "NoNorm",
    "StackedLinear",
    "action_one_hot",
    "append_agent_id",
    "encode_observations",
    "encoder_features",
    "make_input_norm",
    "per_group_flags",
]


def per_group_flags(
    value: bool | Mapping[str, bool], group_names: Sequence[str], what: str
) -> list[bool]:
    """One flag per group from a single bool or a ``{group: bool}`` mapping (missing = False).

    ``what`` names the option in the error for an unknown group.
    """
    if isinstance(value, Mapping):
        unknown = sorted(set(value) - set(group_names))
        if unknown:
            raise ValueError(
                f"{what} names unknown group(s) {unknown}; the groups are {list(group_names)}"
            )
        return [bool(value.get(g, False)) for g in group_names]
    return [bool(value)] * len(group_names)


def _uniform_(tensor: torch.Tensor, fan_in: int) -> None:
    # nn.Linear's default initialization amounts to U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for both
    # weight and bias; the stacked layers use the same so that they train like MAAC's.
    bound = 1.0 / math.sqrt(fan_in) if fan_in > 0 else 0.0
    nn.init.uniform_(tensor, -bound, bound)


#: below this many output features a stacked layer on CPU computes its product transposed
#: (``(wᵀ xᵀ)ᵀ``, :class:`_NarrowProduct`): measured on a Zen 5 at ``[4, 1024, 128] → 5``, the
#: forward takes 0.18 instead of 0.89 ms and the weight gradient 0.17 instead of 0.95 ms (the
#: library's kernel for a 5-wide output streams the input at ~2 GB/s); from 16 both agree
NARROW_OUT = 16


class _NarrowProduct(torch.autograd.Function):
    """``x @ w (+ bias)`` for ``x [b, m, k]``, ``w [b, k, o]`` with a narrow ``o``, each product
    in the orientation the CPU's matmul is fast in: the forward and the weight gradient as
    ``o``-row products (``wᵀ xᵀ``, ``gᵀ x``), the input gradient as ``g wᵀ``. Exact up to
    float rounding; its backward is made of differentiable ops (a vmap rule is generated)."""

    generate_vmap_rule = True

    @staticmethod
    def forward(x, w, bias):
        wt, xt = w.transpose(1, 2), x.transpose(1, 2)
        out = torch.bmm(wt, xt) if bias is None else torch.baddbmm(bias.transpose(1, 2), wt, xt)
        return out.transpose(1, 2).contiguous()

    @staticmethod
    def setup_context(ctx, inputs, output):
        x, w, bias = inputs
        ctx.save_for_backward(x, w)
        ctx.has_bias = bias is not None

    @staticmethod
    def backward(ctx, g):
        x, w = ctx.saved_tensors
        gx = torch.bmm(g, w.transpose(1, 2)) if ctx.needs_input_grad[0] else None
        gw = torch.bmm(g.transpose(1, 2), x).transpose(1, 2) if ctx.needs_input_grad[1] else None
        gb = g.sum(1, keepdim=True) if ctx.has_bias and ctx.needs_input_grad[2] else None
        return gx, gw, gb


class StackedLinear(nn.Module):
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
        agent_id: bool = False,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        if agent_id and not shared:
            raise ValueError("StackedLinear: agent_id=True is for a shared layer (shared=True)")
        self.n_agents = n_agents
        self.in_features = in_features
        self.out_features = out_features
        self.shared = shared
        # the last n_agents input features are the agent's one-hot index (append_agent_id),
        # never passed: [x, e_i] @ W = x @ W[:d] + W[d + i], a per-agent bias, without the
        # concatenation or a matmul over the index columns (n_agents of them, so O(N²) FLOPs
        # per layer at N agents); the weight keeps the index rows, state dicts are unchanged
        self.agent_id = agent_id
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

    def forward(self, *parts: torch.Tensor) -> torch.Tensor:
        """``[n, M, in]`` -> ``[n, M, out]``; several inputs are taken as their concatenation.

        ``layer(a, b)`` equals ``layer(torch.cat([a, b], -1))`` without the concatenation: each
        part meets its block of rows of the weight, accumulated into one output in place.
        """
        sizes = [p.shape[-1] for p in parts]
        ids = self.n_agents if self.agent_id else 0
        if not parts or sum(sizes) != self.in_features - ids:
            raise ValueError(
                f"StackedLinear: inputs with {sizes} features (sum {sum(sizes)}), "
                f"expected {self.in_features - ids}"
                + (f" (the agent index's {ids} columns are the layer's own)" if ids else "")
            )
        if not ids:
            return self._affine(parts, sizes, self.weight)
        d = self.in_features - ids
        out = self._affine(parts, sizes, self.weight[:, :d])
        return out.add_(self.weight[0, d:].unsqueeze(1).to(out.dtype))

    def _affine(self, parts, sizes, weight: torch.Tensor) -> torch.Tensor:
        x = parts[0]
        if (
            len(parts) == 1
            and self.out_features < NARROW_OUT
            and x.device.type == "cpu"
            and not torch.is_autocast_enabled("cpu")
            and x.dtype == weight.dtype
        ):
            n, m, _ = x.shape
            if self.shared:  # one product over agents x batch, as below
                out = _NarrowProduct.apply(x.reshape(1, n * m, x.shape[-1]), weight, self.bias)
                return out.reshape(n, m, self.out_features)
            return _NarrowProduct.apply(x, weight, self.bias)
        weights = (weight,) if len(parts) == 1 else weight.split(sizes, dim=1)
        if self.shared:
            # One large GEMM over agents x batch beats a broadcast bmm: torch.matmul folds
            # [n, M, in] @ [in, out] into one mm, and its result is no view of it, so that the
            # caller's in-place activation (and the agent index's add_) costs no CopySlices in
            # the backward (a clone and a copy of the gradient each; measured at [8, 1024, 128]
            # -> 128 with a leaky_relu_: 38 ms of copies through a reshape, 0.05 through matmul)
            out = None
            for part, w in zip(parts, weights):
                y = torch.matmul(part, w[0])
                out = y if out is None else out.add_(y)
            return out if self.bias is None else out.add_(self.bias[0])
        out = None
        for part, w in zip(parts, weights):
            if out is not None:
                out.baddbmm_(part.to(out.dtype), w.to(out.dtype))
            elif self.bias is None:
                out = torch.bmm(part, w)
            else:
                out = torch.baddbmm(self.bias, part, w)
        return out

    def extra_repr(self) -> str:
        return (
            f"n_agents={self.n_agents}, in_features={self.in_features}, "
            f"out_features={self.out_features}, shared={self.shared}, "
            f"bias={self.bias is not None}" + (", agent_id=True" if self.agent_id else "")
        )


class AgentBatchNorm(nn.Module):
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
        if present is not None:
            mean, var = self._masked_batch_stats(x, present)
            return (x - mean) * torch.rsqrt(var + self.eps)
        m = x.shape[1]
        if self.track_running_stats and not (self.training and m > 1):
            return (x - self.running_mean.unsqueeze(1)) * torch.rsqrt(
                self.running_var.unsqueeze(1) + self.eps
            )
        # Two passes, the centred input kept for the output: forward and backward in 2.6
        # instead of 6.5 ms with var_mean at [6, 1024, 86-91] (one thread, a Zen 5; its
        # backward over a middle dimension is slow). torch's own batch norm is faster still
        # (1.5-1.9 ms) but its statistics change with the thread count; these do not.
        mean = x.mean(dim=1, keepdim=True)
        centred = x - mean
        var = centred.square().mean(dim=1, keepdim=True)
        if self.training and self.track_running_stats:
            with torch.no_grad():
                # mul_/add_ rather than lerp_: they have vmap batching rules.
                keep = 1.0 - self.momentum
                self.running_mean.mul_(keep).add_(mean.squeeze(1), alpha=self.momentum)
                self.running_var.mul_(keep).add_(var.squeeze(1), alpha=self.momentum * m / (m - 1))
        return centred * torch.rsqrt(var + self.eps)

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


class NoNorm(nn.Module):
    """Stands in for :class:`AgentBatchNorm` when input normalization is switched off."""

    def forward(self, x: torch.Tensor, present: torch.Tensor | None = None) -> torch.Tensor:
        return x


def make_input_norm(enabled: bool, n_agents: int, num_features: int, **kwargs) -> nn.Module:
    """MAAC's per-agent input ``BatchNorm1d(affine=False)``, or an identity when disabled."""
    if enabled:
        return AgentBatchNorm(n_agents, num_features, **kwargs)
    return NoNorm()


def append_agent_id(x: torch.Tensor) -> torch.Tensor:
    """Appends each agent's one-hot index to agent-major ``x`` ``[n, M, d]`` -> ``[n, M, d + n]``.

    A network shared by the agents of a group needs to know which agent it computes for.
    """
    n, m, _ = x.shape
    ids = torch.eye(n, dtype=x.dtype, device=x.device).unsqueeze(1).expand(n, m, n)
    return torch.cat([x, ids], dim=-1)


def action_one_hot(
    action: torch.Tensor, obs: torch.Tensor, group: str, n_actions: int
) -> torch.Tensor:
    """Returns the actions of one group as a float one-hot ``[*B, n, A]`` in ``obs``'s dtype."""
    batch_agents = obs.shape[:-1]
    if action.shape == batch_agents:
        if action.is_floating_point() or action.dtype == torch.bool:
            raise ValueError(
                f"Group {group!r}: categorical actions of shape {tuple(action.shape)} must be "
                f"integer indices, got {action.dtype}"
            )
        # Compared against arange rather than F.one_hot, which reads the values (not vmap-safe).
        classes = torch.arange(n_actions, device=action.device)
        return (action.unsqueeze(-1) == classes).to(obs.dtype)
    if action.shape == (*batch_agents, n_actions):
        return action.to(obs.dtype)
    raise ValueError(
        f"Group {group!r}: expected actions as categorical indices [*B, n_agents] = "
        f"{tuple(batch_agents)} or one-hot [*B, n_agents, n_actions] = "
        f"{(*batch_agents, n_actions)}, got {tuple(action.shape)}"
    )


def encoder_features(encoder: nn.Module | None, obs_dim: int, group: str) -> int:
    """The feature size an observation encoder outputs (``obs_dim`` without one)."""
    if encoder is None:
        return obs_dim
    if not isinstance(encoder, nn.Module):
        raise TypeError(
            f"obs_encoders[{group!r}] must be a torch.nn.Module, got {type(encoder).__name__}"
        )
    out = getattr(encoder, "out_features", None)
    if isinstance(out, bool) or not isinstance(out, int) or out < 1:
        raise ValueError(
            f"obs_encoders[{group!r}] ({type(encoder).__name__}) must have a positive int "
            f"attribute out_features (the size of the features it outputs), got {out!r}"
        )
    return out


def encode_observations(encoder: nn.Module | None, obs: torch.Tensor) -> torch.Tensor:
    """Agent-major ``obs [n, M, d]`` through a per-group encoder -> ``[n, M, out_features]``.

    One call for all agents of the group (the encoder is shared by them); without an encoder,
    ``obs`` itself.
    """
    if encoder is None:
        return obs
    n, m, d = obs.shape
    out = encoder(obs.reshape(n * m, d))
    if out.dim() != 2 or out.shape[0] != n * m:
        raise ValueError(
            f"{type(encoder).__name__}: an observation encoder maps [M, {d}] to "
            f"[M, out_features], got {tuple(out.shape)} from [{n * m}, {d}]"
        )
    return out.reshape(n, m, out.shape[-1])
