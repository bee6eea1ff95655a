"""The attention's two products on agent-major tensors, for small agent counts (C++ route).

The critic keeps queries, keys and values agent-major, ``[N, M, H·dh]`` (one batched matmul per
per-agent layer). The logits ``q_i · k_j`` and the attended values ``Σ_j w_ij v_j`` are, per
sample and head, ``N × N × dh`` products: at MAAC's 8 agents, 4096 matrices of ``8 × 8 × 32``
per batch of 1024. ``torch.bmm`` needs them in a ``[M·H, N, dh]`` layout (a copy of q, k and v,
and of the result back) and pays a call per matrix (4-10 GFLOP/s measured at these shapes,
``python -m benchmarks.update --profile --by-shape``); :func:`pair_dots` and
:func:`weighted_sum` read and write the agent-major tensors in place, one small loop nest per
``(m, h)`` (``csrc/agent_products.h``), forward and backward. Past :data:`MAX_AGENTS` the
matrices are large enough for ``bmm`` to win, and the critic keeps it. The critic takes them
where its attention chain takes the C++ route (:func:`~torchrl_sparse_attn.fused.resolve_route`:
float32/float64 on CPU, the extension built, no functorch transform), up to that many agents.

Example:
    >>> import torch
    >>> from torchrl_sparse_attn.fused import products
    >>> q, k = torch.randn(3, 5, 8), torch.randn(3, 5, 8)  # [N, M, H * dh], 2 heads of 4
    >>> def heads(t):  # [N, M, H * dh] -> [M, H, N, dh], the layout bmm needs
    ...     return t.reshape(3, 5, 2, 4).permute(1, 2, 0, 3)
    >>> if products.available():
    ...     logits = products.pair_dots(q, k, heads=2)  # [M, H, N, N]
    ...     assert torch.allclose(logits, heads(q) @ heads(k).transpose(-1, -2), atol=1e-6)
"""

from __future__ import annotations

import torch

from . import _cpp

__all__ = ["MAX_AGENTS", "available", "pair_dots", "weighted_sum"]

#: the largest agent count for which the critic takes these products instead of ``bmm``
#: (the crossover measured by ``python -m benchmarks.agent_products``: faster at 4 and 8 agents,
#: slower from 12 on, benchmarks/results/agent_products.md)
MAX_AGENTS = 8


def available() -> bool:
    """Whether the C++ extension that holds the products builds and loads here."""
    return _cpp.available()


class _AgentMajorProduct(torch.autograd.Function):
    """The two products' shared plumbing: the inputs made contiguous and saved, a backward
    (once differentiable) that takes only the gradients asked for. Subclasses give the
    extension's forward call (``_product``) and the two input gradients (``_grads``), each of
    which is the other product."""

    @classmethod
    def forward(cls, ctx, first, second, heads):
        first, second = first.contiguous(), second.contiguous()
        ctx.save_for_backward(first, second)
        ctx.heads = heads
        return cls._product(_cpp.load(), first, second, heads)

    @classmethod
    @torch.autograd.function.once_differentiable
    def backward(cls, ctx, grad):
        first, second = ctx.saved_tensors
        grads = cls._grads(_cpp.load(), grad.contiguous(), first, second, ctx.heads)
        return *(g() if need else None for g, need in zip(grads, ctx.needs_input_grad)), None


class _PairDots(_AgentMajorProduct):
    @staticmethod
    def _product(ext, a, b, heads):
        return ext.pair_dots(a, b, heads)

    @staticmethod
    def _grads(ext, grad, a, b, heads):
        # d/da_i = Σ_j g_ij b_j, d/db_j = Σ_i g_ij a_i
        return (lambda: ext.weighted_sum(grad, b, False), lambda: ext.weighted_sum(grad, a, True))


class _WeightedSum(_AgentMajorProduct):
    @staticmethod
    def _product(ext, w, x, heads):
        return ext.weighted_sum(w, x, False)

    @staticmethod
    def _grads(ext, grad, w, x, heads):
        # d/dw_ij = g_i · x_j, d/dx_j = Σ_i w_ij g_i
        return (lambda: ext.pair_dots(grad, x, heads), lambda: ext.weighted_sum(w, grad, True))


def _check(name: str, t: torch.Tensor) -> None:
    if t.dim() != 3:
        raise ValueError(f"{name} must be agent-major [N, M, H * dh], got shape {tuple(t.shape)}")


def pair_dots(a: torch.Tensor, b: torch.Tensor, heads: int) -> torch.Tensor:
    """Per-head dot products of agent-major rows: ``[M, H, N_a, N_b]`` with entry
    ``(m, h, i, j) = a[i, m, h·dh:(h+1)·dh] · b[j, m, h·dh:(h+1)·dh]`` (the unscaled logits
    for queries ``a`` and keys ``b``), differentiable in both.

    Args:
        a: ``[N_a, M, H·dh]``.
        b: ``[N_b, M, H·dh]``, ``a``'s dtype.
        heads: ``H``; ``H·dh`` must be a multiple of it.
    """
    _check("a", a)
    _check("b", b)
    if a.shape[1:] != b.shape[1:] or a.shape[2] % heads:
        raise ValueError(
            f"pair_dots: a {tuple(a.shape)} and b {tuple(b.shape)} must share [M, H * dh] "
            f"with H * dh a multiple of heads={heads}"
        )
    return _PairDots.apply(a, b, heads)


def weighted_sum(w: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Per-head weighted sums of agent-major rows: ``[N_out, M, H·dh]`` with row ``(i, m)`` of
    head ``h`` ``Σ_j w[m, h, i, j] · x[j, m, h·dh:(h+1)·dh]`` (the attended values for
    weights ``w`` and values ``x``), differentiable in both.

    Args:
        w: ``[M, H, N_out, N_in]``.
        x: ``[N_in, M, H·dh]``, ``w``'s dtype.
    """
    _check("x", x)
    if (
        w.dim() != 4
        or w.shape[0] != x.shape[1]
        or w.shape[3] != x.shape[0]
        or (x.shape[2] % w.shape[1])
    ):
        raise ValueError(
            f"weighted_sum: w {tuple(w.shape)} must be [M, H, N_out, N_in] for x "
            f"{tuple(x.shape)} = [N_in, M, H * dh]"
        )
    return _WeightedSum.apply(w, x, w.shape[1])
