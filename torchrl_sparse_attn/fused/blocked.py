"""The whole attention, ``q, k, v`` to weights, attended values and regularizer, a few samples at
a time (C++ route, large agent counts).

Past a few dozen agents each ``[M, H, N, N]`` tensor of the op-by-op attention leaves the cache
(1 GiB at 256 agents and a batch of 1024): the logits are written by one ``bmm``, read by the
chain, the weights written, read again by the second ``bmm``, and the backward does it again
with the gradients, each pass at memory speed; ``bmm`` also needs the heads of the agent-major
``q, k, v`` as contiguous ``[M·H, N, dh]`` copies. Here the batch is cut into blocks whose
``[m, H, N, N]`` logits fit in the cache (:func:`block_size`), and each block runs the
products and the fused chain (:func:`~torchrl_sparse_attn.fused.chain.attention_chain`'s C++
kernels) while its tensors are in the cache. Only the weights are kept, for the backward and
for MAAC's attention statistics; the logits are recomputed per block in the backward (one
``N × N × dh`` product per sample, a sixth of the attention's), so neither the logits nor
their gradient ever exist at full size.

Values and gradients equal the op-by-op path's (tests/test_blocked_attention.py): the same
kernels on the same numbers, block by block.

``torch.nn.functional.scaled_dot_product_attention`` blocks its softmax the same way but cannot
serve: it has no γ-sparsemax or 1.5-entmax, returns no weights (MAAC's attention statistics
read them) and no MAAC logit regularizer.

Example:
    >>> import torch
    >>> from torchrl_sparse_attn.fused import blocked
    >>> q, k, v = (torch.randn(6, 5, 8) for _ in range(3))  # [N, M, H * dh], 2 heads of 4
    >>> if blocked.available():
    ...     w, x, reg = blocked.attention(q, k, v, heads=2, normalizer="softmax")
    ...     assert w.shape == (5, 2, 6, 6) and x.shape == (6, 5, 8) and reg.shape == (5, 2, 6)
"""

from __future__ import annotations

import math
from typing import Optional

import torch

from . import _cpp
from .chain import _KIND, NORMALIZERS, GammaLike, _gamma_tensor, _raise_flags

__all__ = ["CACHE_BYTES", "MIN_AGENTS", "attention", "available", "block_size"]

#: the smallest agent count for which the critic takes the blocked attention on the C++ route
#: (measured, attention forward+backward at a batch of 1024, 4 heads of 32, one thread: on a Zen
#: 3 with glibc's allocator 0.90x of the op-by-op time at 48 agents, 0.63x at 64, 0.47x at
#: 256, but 1.05x at 32; on a Zen 5 with freed memory kept (train.py's default, which removes
#: most of the page faults the op-by-op path's full-size tensors cost) 0.91-0.96x at 32 to 64
#: agents, 0.79-1.01x at 128, 0.84-0.99x at 256: benchmarks/results/attention_chain_blocks.md;
#: at two threads 0.97-1.07x at 48 to 128 agents, 0.72-1.01x at 256: ..._blocks_2threads.md;
#: its peak memory stays lower at every size: 3.7 against 6.4 GiB for the 256-agent update)
MIN_AGENTS = 48

#: the size of one block's logits: within a core's share of the last-level cache with room for
#: its weights, gradients and head copies (on 2-core EPYC VMs 256 KiB and 1 MiB blocks measured
#: within a few percent of each other, 4 MiB 5-15% slower:
#: ``python -m benchmarks.attention_chain --sections blocks``)
CACHE_BYTES = 1 << 20


def available() -> bool:
    """Whether the C++ extension that holds the chain builds and loads here."""
    return _cpp.available()


def block_size(m: int, heads: int, n: int, itemsize: int, cache_bytes: int = CACHE_BYTES) -> int:
    """Samples per block: as many as keep a block's ``[m, H, N, N]`` within ``cache_bytes``
    (at least one, at most ``m``)."""
    per_sample = heads * n * n * itemsize
    return max(1, min(m, cache_bytes // per_sample))


def _heads(t: torch.Tensor, heads: int) -> torch.Tensor:
    """Agent-major ``[N, m, H·dh]`` -> contiguous ``[m·H, N, dh]``."""
    n, m, c = t.shape
    return t.reshape(n, m, heads, c // heads).permute(1, 2, 0, 3).reshape(m * heads, n, -1)


class _BlockedAttention(torch.autograd.Function):
    @staticmethod
    def forward(ctx, q, k, v, gamma, present, heads, sqrt_d, kind, normalizer, block):
        ext = _cpp.load()
        n, m, c = q.shape
        dh = c // heads
        g = gamma.detach().to(q.dtype).contiguous() if kind == 1 else None
        weights = q.new_empty(m, heads, n, n)
        reg = q.new_empty(m, heads, n)
        x = q.new_empty(n, m, heads, dh)
        flags = 0
        for s in range(0, m, block):
            e = min(m, s + block)
            qh, kh, vh = (_heads(t[:, s:e], heads) for t in (q, k, v))
            logits = torch.bmm(qh, kh.transpose(1, 2)).view(e - s, heads, n, n)
            pres = present[s:e] if present is not None else None
            w, r, f = ext.chain_forward(logits, pres, g, sqrt_d, kind, True, True)
            flags |= int(f)
            weights[s:e] = w
            reg[s:e] = r
            xb = torch.bmm(w.view((e - s) * heads, n, n), vh)  # [m·H, N, dh]
            x[:, s:e] = xb.view(e - s, heads, n, dh).permute(2, 0, 1, 3)
        _raise_flags(flags, normalizer)
        ctx.save_for_backward(q, k, v, weights, g if g is not None else q.new_empty(0))
        ctx.present, ctx.heads, ctx.sqrt_d, ctx.kind, ctx.block = (
            present,
            heads,
            sqrt_d,
            kind,
            block,
        )
        ctx.set_materialize_grads(False)
        return weights, x.view(n, m, c), reg

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_weights, grad_x, grad_reg):
        q, k, v, weights, g = ctx.saved_tensors
        ext = _cpp.load()
        heads, block, kind = ctx.heads, ctx.block, ctx.kind
        n, m, c = q.shape
        dh = c // heads
        need_gamma = kind == 1 and ctx.needs_input_grad[3]
        gq, gk, gv = (torch.zeros_like(t) for t in (q, k, v))
        dgamma = torch.zeros(heads, dtype=q.dtype) if need_gamma else None
        for s in range(0, m, block):
            e = min(m, s + block)
            b = e - s
            qh, kh, vh = (_heads(t[:, s:e], heads) for t in (q, k, v))
            w = weights[s:e]
            wf = w.reshape(b * heads, n, n)
            if grad_x is not None:
                gx = _heads(grad_x[:, s:e], heads)
                grad_w = torch.bmm(gx, vh.transpose(1, 2)).view(b, heads, n, n)
                gvh = torch.bmm(wf.transpose(1, 2), gx)
                gv[:, s:e] = gvh.view(b, heads, n, dh).permute(2, 0, 1, 3).reshape(n, b, c)
            else:
                grad_w = torch.zeros_like(w)
            if grad_weights is not None:
                grad_w = grad_w + grad_weights[s:e]
            logits = torch.bmm(qh, kh.transpose(1, 2)).view(b, heads, n, n)
            pres = ctx.present[s:e] if ctx.present is not None else None
            gr = grad_reg[s:e] if grad_reg is not None else None
            grad_z, grad_g = ext.chain_backward(
                logits,
                w,
                grad_w,
                gr,
                pres,
                g if kind == 1 else None,
                ctx.sqrt_d,
                kind,
                need_gamma,
                True,
            )
            if need_gamma:
                dgamma += grad_g.sum((0, 2))
            gz = grad_z.view(b * heads, n, n)
            gqh = torch.bmm(gz, kh)
            gkh = torch.bmm(gz.transpose(1, 2), qh)
            gq[:, s:e] = gqh.view(b, heads, n, dh).permute(2, 0, 1, 3).reshape(n, b, c)
            gk[:, s:e] = gkh.view(b, heads, n, dh).permute(2, 0, 1, 3).reshape(n, b, c)
        return gq, gk, gv, dgamma, None, None, None, None, None, None


def attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    *,
    heads: int,
    normalizer: str = "softmax",
    gamma: GammaLike = None,
    present: Optional[torch.Tensor] = None,
    cache_bytes: int = CACHE_BYTES,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """MAAC's attention from agent-major queries, keys and values, block by block.

    Args:
        q, k, v: ``[N, M, H·dh]`` float32/float64 CPU tensors (agent ``i``'s row of sample
            ``m`` holds its ``H`` heads side by side).
        heads: ``H``.
        normalizer: ``"softmax"``, ``"sparsemax"`` (γ-sparsemax) or ``"entmax15"``.
        gamma: γ-sparsemax's γ (a float, or a tensor of 1 or ``H`` values, differentiable).
        present: ``[M, N]`` bool, which agents are present (``None``: all).
        cache_bytes: the size of a block's logits (:func:`block_size`).

    Returns:
        ``(weights [M, H, N, N], attended values [N, M, H·dh], reg [M, H, N])``, as
        :func:`~torchrl_sparse_attn.fused.chain.attention_chain` and the two products give
        them, each differentiable.
    """
    if normalizer not in NORMALIZERS:
        raise ValueError(f"normalizer={normalizer!r}: expected one of {list(NORMALIZERS)}")
    if not available():
        raise RuntimeError("blocked attention: the C++ extension is not available here")
    for name, t in (("q", q), ("k", k), ("v", v)):
        if t.dim() != 3 or t.shape != q.shape:
            raise ValueError(
                f"{name} must be agent-major [N, M, H * dh] like q {tuple(q.shape)}, "
                f"got {tuple(t.shape)}"
            )
    if q.shape[2] % heads:
        raise ValueError(f"the width {q.shape[2]} is not a multiple of heads={heads}")
    if q.device.type != "cpu" or q.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"blocked attention runs on float32/float64 CPU tensors, got {q.dtype}")
    n, m = q.shape[0], q.shape[1]
    if present is not None:
        if present.shape != (m, n):
            raise ValueError(f"present must be [M, N] = {(m, n)}, got {tuple(present.shape)}")
        present = present.to(torch.bool).contiguous()
    kind = _KIND[normalizer]
    gamma_t = _gamma_tensor(gamma, heads, q)
    block = block_size(m, heads, n, q.element_size(), cache_bytes)
    sqrt_d = math.sqrt(q.shape[2] // heads)
    return _BlockedAttention.apply(
        q, k, v, gamma_t, present, heads, sqrt_d, kind, normalizer, block
    )
