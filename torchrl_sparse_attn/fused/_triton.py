"""The Triton route: the attention chain as two Triton kernels, forward and backward.

Each program takes ``BLOCK_R`` rows of up to ``BLOCK_N <= 256`` keys (``N`` padded to a power
of two) and does the whole row in registers: the allowed keys (not itself, present), ``z /
√d``, the normalizer, the regularizer's mean square, and in the backward the closed-form
vector-Jacobian products (and γ's gradient per row, summed per head by torch).  Nothing is
read back to the host: γ is a device tensor (``[H]``; a schedule writes it in place), the
sparse searches loop inside the kernel until every row of the block has converged, and NaN or
+inf scores are not checked (the reference's checks need a host sync), so the whole update can
be captured in a CUDA graph whatever the normalizer.

γ-sparsemax runs Michelot's iteration from ``tau = -1`` (exact: it stops when the support size
repeats, at most ``N`` steps).  1.5-entmax runs the reference's search (closed forms
alternating around the threshold, Newton's step where a closed form has no root) for at most
``ENTMAX_MAX_EVALS`` evaluations; the reference finishes a row still open then by sorting,
which the kernel does not (no such row in the tests: it would take exact ties at the
threshold), and keeps its last point.  Compute is float32 (float64 for float64 logits).

Tested on CPU with Triton's interpreter (``TRITON_INTERPRET=1``, tests/test_attention_chain.py);
``benchmarks/gpu_check.sh`` times it on CUDA.
"""

from __future__ import annotations

import functools

import torch

MAX_N = 256
ENTMAX_MAX_EVALS = 24


@functools.lru_cache(maxsize=1)
def available() -> bool:
    """Whether triton can be imported (the ``triton`` extra)."""
    try:
        import triton  # noqa: F401
        import triton.language  # noqa: F401
    except Exception:
        return False
    return True


@functools.lru_cache(maxsize=1)
def _kernels():
    from . import _triton_kernels

    return _triton_kernels.forward_kernel, _triton_kernels.backward_kernel


def _blocks(n: int) -> tuple[int, int]:
    import triton

    block_n = max(2, triton.next_power_of_2(n))
    block_r = max(1, min(64, 2048 // block_n))
    return block_r, block_n


class _TritonChain(torch.autograd.Function):
    @staticmethod
    def forward(ctx, logits, gamma, present, sqrt_d, kind):
        import triton

        fwd, _ = _kernels()
        m, h, n, _ = logits.shape
        rows = m * h * n
        block_r, block_n = _blocks(n)
        weights = torch.empty_like(logits)
        reg = torch.empty(m, h, n, dtype=logits.dtype, device=logits.device)
        g = gamma.detach().contiguous()
        pres = present if present is not None else logits  # a dummy pointer when absent
        grid = (triton.cdiv(rows, block_r),)
        fwd[grid](
            logits, pres, g, weights, reg, rows, h, n, sqrt_d,
            HAS_PRES=present is not None, KIND=kind, F64=logits.dtype == torch.float64,
            BLOCK_R=block_r, BLOCK_N=block_n, MAX_EVALS=ENTMAX_MAX_EVALS,
        )  # fmt: skip
        ctx.save_for_backward(logits, weights, g)
        ctx.present, ctx.sqrt_d, ctx.kind = present, sqrt_d, kind
        ctx.set_materialize_grads(False)
        return weights, reg

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_w, grad_reg):
        import triton

        _, bwd = _kernels()
        logits, weights, g = ctx.saved_tensors
        m, h, n, _ = logits.shape
        rows = m * h * n
        block_r, block_n = _blocks(n)
        need_gamma = ctx.kind == 1 and ctx.needs_input_grad[1]
        if grad_w is None:
            grad_w = torch.zeros_like(weights)
        grad_w = grad_w.contiguous()
        dz = torch.empty_like(logits)
        dg = torch.empty(rows, dtype=logits.dtype, device=logits.device) if need_gamma else dz
        greg = grad_reg.contiguous() if grad_reg is not None else logits
        pres = ctx.present if ctx.present is not None else logits
        grid = (triton.cdiv(rows, block_r),)
        bwd[grid](
            logits, weights, grad_w, greg, pres, g, dz, dg, rows, h, n, ctx.sqrt_d,
            HAS_PRES=ctx.present is not None, HAS_GREG=grad_reg is not None, NEED_G=need_gamma,
            KIND=ctx.kind, F64=logits.dtype == torch.float64, BLOCK_R=block_r, BLOCK_N=block_n,
        )  # fmt: skip
        dgamma = dg.view(m, h, n).sum((0, 2)).to(g.dtype) if need_gamma else None
        return dz if ctx.needs_input_grad[0] else None, dgamma, None, None, None


def chain(logits, gamma, present, sqrt_d: float, kind: int):
    """``(weights, reg rows)`` of :func:`..chain.attention_chain` on the Triton route."""
    if logits.shape[-1] > MAX_N:
        raise ValueError(
            f"route='triton' takes rows of at most {MAX_N} keys, got N = {logits.shape[-1]}"
        )
    if not available():
        raise RuntimeError(
            "route='triton' needs triton (pip install 'torchrl-sparse-attn[triton]')"
        )
    return _TritonChain.apply(logits, gamma.to(logits.dtype), present, sqrt_d, kind)
