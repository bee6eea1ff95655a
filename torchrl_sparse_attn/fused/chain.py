"""The attention chain of MAAC's critic in one call, forward and backward.

From the unscaled logits ``q_i · k_j`` (``[M, H, N, N]``, the batched matmul's output) to the
attention weights and MAAC's logit regularizer: the ``1/√d`` scale, the self mask and the
absent agents, the normalizer (softmax, γ-sparsemax with one γ per head, fixed, scheduled or
learned, 1.5-entmax) and the regularizer's squares, with the backward of all of it, and no
``[M, H, N, N]`` temporary besides the weights (forward) and the logits' gradient (backward).

Routes (``route=``), all exact against the op-by-op path (tests/test_attention_chain.py):

- ``"reference"``: today's path, op by op (:mod:`._reference`).
- ``"cpp"``: a C++ extension (:mod:`._cpp`), compiled on first use for the machine's widest
  vector registers; ``"reference"`` where no compiler is found. Its forward takes as many
  rows at once as a register has lanes (16 floats with AVX-512), one row per lane, and finds
  the sparse thresholds by the reference's exact iterations in all lanes together; its
  backward reads each row in one-register chunks.
- ``"compile"``: the chain as plain torch functions compiled by ``torch.compile``
  (:mod:`._compiled`).
- ``"triton"``: Triton kernels (:mod:`._triton`, the ``triton`` extra), on CUDA tensors, or on
  CPU tensors under ``TRITON_INTERPRET=1``; no host sync, so a CUDA graph can hold them.

The scale is applied as each logit is loaded (``z / √d``, the division the reference makes), so
it costs no pass of its own, and the regularizer is taken of the unscaled ``z``, as MAAC's.

Subgradients, where the Jacobian jumps: γ-sparsemax's support is ``{p > 0}`` (an entry exactly
at the threshold gets no gradient, as in :func:`~torchrl_sparse_attn.normalizers.gamma_sparsemax`);
1.5-entmax's ``sqrt(p)`` is 0 there; a row with nothing to attend has zero weights and zero
gradients.
"""

from __future__ import annotations

import math
import os
from typing import Optional, Union

import torch

from . import _compiled, _cpp, _reference

__all__ = [
    "FUSED_OPTIONS",
    "NORMALIZERS",
    "ROUTES",
    "attention_chain",
    "normalize_rows",
    "resolve_route",
]

#: the normalizers the fused routes implement (registry names)
NORMALIZERS = ("softmax", "sparsemax", "entmax15")
#: the routes :func:`attention_chain` takes
ROUTES = ("reference", "cpp", "compile", "triton")
#: the values of the critic's ``fused`` option (``attn.fused``): a route, ``"auto"`` or ``"off"``
FUSED_OPTIONS = ("auto", "off", "cpp", "compile", "triton")
_KIND = {"softmax": 0, "sparsemax": 1, "entmax15": 2}
_MESSAGES = {1: "z contains NaN in an unmasked entry", 2: "z contains +inf in an unmasked entry"}
_NAMES = {"softmax": "masked_softmax", "sparsemax": "gamma_sparsemax", "entmax15": "entmax15"}

GammaLike = Union[float, torch.Tensor, None]


def _raise_flags(flags: int, normalizer: str) -> None:
    for bit in (1, 2):
        if flags & bit:
            raise ValueError(f"{_NAMES[normalizer]}: {_MESSAGES[bit]}")


def _triton_ready(device: torch.device) -> bool:
    from . import _triton

    if not _triton.available():
        return False
    return device.type == "cuda" or os.environ.get("TRITON_INTERPRET") == "1"


def resolve_route(option: str, device, dtype: torch.dtype, normalizer: str) -> str:
    """The route a critic with ``fused=option`` takes for logits of ``device`` and ``dtype``.

    ``"off"`` and anything the fused routes do not cover (another normalizer, bf16/fp16 logits
    on CPU, a functorch transform such as ``torch.vmap`` around the critic) give
    ``"reference"``; ``"auto"`` is the C++ route on CPU (where it builds) and the Triton route
    on CUDA (where triton is installed); a named route falls back to ``"reference"`` where it
    cannot run here.

    Example:
        >>> resolve_route("off", "cpu", torch.float32, "sparsemax")
        'reference'
        >>> resolve_route("cpp", "cpu", torch.float32, "my_normalizer")
        'reference'
    """
    if option not in FUSED_OPTIONS:
        raise ValueError(f"fused={option!r} is unknown: expected one of {list(FUSED_OPTIONS)}")
    device = torch.device(device)
    if option == "off" or normalizer not in NORMALIZERS:
        return "reference"
    if torch._C._are_functorch_transforms_active():
        return "reference"
    if option == "auto":
        option = "triton" if device.type == "cuda" else "cpp"
    if option == "cpp":
        ok = device.type == "cpu" and dtype in (torch.float32, torch.float64) and _cpp.available()
        return "cpp" if ok else "reference"
    if option == "triton":
        ok = dtype in (torch.float32, torch.float64, torch.bfloat16, torch.float16)
        return "triton" if ok and _triton_ready(device) else "reference"
    return "compile"


def _gamma_tensor(gamma: GammaLike, n_heads: int, like: torch.Tensor) -> torch.Tensor:
    """γ as ``[H]`` (a float filled in, a tensor broadcast; the tensor keeps its graph)."""
    if isinstance(gamma, torch.Tensor):
        g = gamma.reshape(-1)
        if g.numel() == 1:
            g = g.expand(n_heads)
        if g.shape != (n_heads,):
            raise ValueError(f"gamma must hold 1 or {n_heads} values (one per head)")
        return g
    if gamma is None:
        gamma = 1.0
    return torch.full((n_heads,), float(gamma), dtype=like.dtype, device=like.device)


class _CppChain(torch.autograd.Function):
    @staticmethod
    def forward(ctx, logits, gamma, present, sqrt_d, kind, normalizer, chain=True):
        ext = _cpp.load()
        g = gamma.detach().to(logits.dtype).contiguous() if kind == 1 else None
        weights, reg, flags = ext.chain_forward(logits, present, g, sqrt_d, kind, chain, chain)
        _raise_flags(int(flags), normalizer)
        ctx.save_for_backward(logits, weights, g if g is not None else logits.new_empty(0))
        ctx.present, ctx.sqrt_d, ctx.kind, ctx.chain = present, sqrt_d, kind, chain
        ctx.set_materialize_grads(False)
        if not chain:
            return weights
        return weights, reg

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_w, grad_reg=None):
        logits, weights, g = ctx.saved_tensors
        need_gamma = ctx.kind == 1 and ctx.needs_input_grad[1]
        if grad_w is None:
            grad_w = torch.zeros_like(weights)
        grad_z, grad_g = _cpp.load().chain_backward(
            logits,
            weights,
            grad_w.contiguous(),
            grad_reg,
            ctx.present,
            g if ctx.kind == 1 else None,
            ctx.sqrt_d,
            ctx.kind,
            need_gamma,
            ctx.chain,
        )
        dgamma = grad_g.sum((0, 2)) if need_gamma else None
        return grad_z if ctx.needs_input_grad[0] else None, dgamma, None, None, None, None, None


class _CompiledChain(torch.autograd.Function):
    @staticmethod
    def forward(ctx, logits, gamma, present, sqrt_d, kind, normalizer):
        g = gamma.detach().to(logits.dtype) if kind == 1 else None
        weights, reg, bad = _compiled.run("forward", logits, present, g, sqrt_d, kind)
        if logits.device.type == "cpu":  # a device would sync here: no checks there
            _raise_flags(int(bad), normalizer)
        ctx.save_for_backward(logits, weights, g if g is not None else logits.new_empty(0))
        ctx.present, ctx.sqrt_d, ctx.kind = present, sqrt_d, kind
        ctx.set_materialize_grads(False)
        return weights, reg

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_w, grad_reg):
        logits, weights, g = ctx.saved_tensors
        need_gamma = ctx.kind == 1 and ctx.needs_input_grad[1]
        if grad_w is None:
            grad_w = torch.zeros_like(weights)
        grad_z, dgamma = _compiled.run(
            "backward",
            logits,
            weights,
            grad_w,
            grad_reg,
            ctx.present,
            g if ctx.kind == 1 else None,
            ctx.sqrt_d,
            ctx.kind,
            need_gamma,
        )
        return grad_z if ctx.needs_input_grad[0] else None, dgamma, None, None, None, None


def normalize_rows(
    z: torch.Tensor, normalizer: str = "softmax", gamma: GammaLike = None
) -> torch.Tensor:
    """The C++ route's normalizer alone over the last dimension of ``z`` (no mask, no scale, no
    regularizer), with its backward: what ``python -m benchmarks.normalizers`` compares with
    ``torch.softmax`` on rows. The reference normalizer where the extension cannot be built, or
    for dtypes other than float32 and float64.

    Example:
        >>> import torch
        >>> normalize_rows(torch.tensor([[1.0, 0.5, -1.0]]), "sparsemax", 1.0)
        tensor([[0.7500, 0.2500, 0.0000]])
    """
    if normalizer not in NORMALIZERS:
        raise ValueError(f"normalizer={normalizer!r}: expected one of {list(NORMALIZERS)}")
    if (
        not _cpp.available()
        or z.device.type != "cpu"
        or z.dtype not in (torch.float32, torch.float64)
        or torch._C._are_functorch_transforms_active()
    ):
        kwargs = {"gamma": 1.0 if gamma is None else gamma} if normalizer == "sparsemax" else {}
        return _reference.NORMALIZERS[normalizer](z, dim=-1, **kwargs)
    k = z.shape[-1]
    z4 = z.reshape(-1, 1, 1, k).contiguous()
    gamma_t = _gamma_tensor(gamma, 1, z4)
    p = _CppChain.apply(z4, gamma_t, None, 1.0, _KIND[normalizer], normalizer, False)
    return p.view(z.shape)


def attention_chain(
    logits: torch.Tensor,
    present: Optional[torch.Tensor] = None,
    *,
    normalizer: str = "softmax",
    gamma: GammaLike = None,
    head_dim: int,
    route: str = "cpp",
) -> tuple[torch.Tensor, torch.Tensor]:
    """MAAC's attention weights and logit regularizer from the unscaled logits, in one call.

    Args:
        logits: ``[M, H, N, N]`` unscaled ``q_i · k_j`` (query agent ``i``, key agent ``j``).
        present: ``[M, N]`` bool, which agents are present (``None``: all); an agent never
            attends to itself nor to an absent agent.
        normalizer: ``"softmax"``, ``"sparsemax"`` (γ-sparsemax) or ``"entmax15"``.
        gamma: γ-sparsemax's γ: a float, or a tensor of 1 or ``H`` values (one per head;
            gradients flow to it, e.g. a learned ``exp(log γ)``). Ignored by the others.
        head_dim: the width ``d`` of a head; the weights normalize ``logits / √d``.
        route: one of :data:`ROUTES` (see the module docstring); a route that cannot run here
            raises, :func:`resolve_route` picks one that can.

    Returns:
        ``(weights [M, H, N, N], reg [M, H, N])``: the weights in ``logits``' dtype (zero on the
        agent itself and absent agents; an agent with nobody to attend gets a row of zeros) and,
        per row, the mean of the squared unscaled logits over the attended agents (0 for an
        empty row). MAAC's per-agent regularizer is ``reg.sum(1)``.

    Raises:
        ValueError: NaN or +inf logits among the attended ones (not on the Triton route, which
            reads nothing back), or an unknown normalizer or route.

    Example:
        >>> import torch
        >>> logits = torch.tensor([[[[0.0, 4.0, 1.0], [2.0, 0.0, 2.0], [0.0, 9.0, 0.0]]]])
        >>> w, reg = attention_chain(logits, normalizer="sparsemax", gamma=1.0, head_dim=4,
        ...                          route="reference")
        >>> w
        tensor([[[[0.0000, 1.0000, 0.0000],
                  [0.5000, 0.0000, 0.5000],
                  [0.0000, 1.0000, 0.0000]]]])
        >>> reg
        tensor([[[ 8.5000,  4.0000, 40.5000]]])
    """
    if normalizer not in NORMALIZERS:
        raise ValueError(f"normalizer={normalizer!r}: expected one of {list(NORMALIZERS)}")
    if route not in ROUTES:
        raise ValueError(f"route={route!r} is unknown: expected one of {list(ROUTES)}")
    if logits.dim() != 4 or logits.shape[-1] != logits.shape[-2]:
        raise ValueError(f"logits must be [M, H, N, N], got {tuple(logits.shape)}")
    if present is not None:
        present = present.to(torch.bool).contiguous()
    if route == "reference":
        g = gamma if normalizer == "sparsemax" else None
        if isinstance(g, torch.Tensor):
            g = _gamma_tensor(g, logits.shape[1], logits)
        return _reference.chain(logits, present, normalizer, 1.0 if g is None else g, head_dim)
    kind = _KIND[normalizer]
    gamma_t = _gamma_tensor(gamma, logits.shape[1], logits)
    sqrt_d = math.sqrt(head_dim)
    logits = logits.contiguous()
    if route == "cpp":
        if not _cpp.available():
            raise RuntimeError("route='cpp': the C++ extension is not available here")
        return _CppChain.apply(logits, gamma_t, present, sqrt_d, kind, normalizer)
    if route == "compile":
        return _CompiledChain.apply(logits, gamma_t, present, sqrt_d, kind, normalizer)
    from . import _triton

    return _triton.chain(logits, gamma_t, present, sqrt_d, kind)
