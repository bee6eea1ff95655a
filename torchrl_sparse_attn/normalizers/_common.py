"""What every normalizer shares: input checks, row reductions, tuning constants, and the
preamble of each public call (:func:`_prepare_and_apply`)."""

from __future__ import annotations

import contextvars
import math
import numbers
from typing import Optional, Union

import torch

GammaLike = Union[float, torch.Tensor]


# Row lengths (K) from which the long-row paths take over.  Measured on CPU (1 thread,
# 2^22 float32 entries, forward + backward): torch.softmax and its backward kernel are ~10x
# slower per entry for K < 16 than from K = 16 on, so below 16 softmax and sparsemax keep
# their elementwise formulations (tuned for the critic's K = 7) and above it use the fused
# kernels; the sort-free 1.5-entmax beats sorting from K = 6 (K = 7: 139 vs 197 ms).
_SPARSEMAX_LONG_ROWS = 16
_ENTMAX_LONG_ROWS = 6
_SOFTMAX_LONG_ROWS = 16
# Entries per chunk of the long-row paths (see _row_chunks).
_CHUNK = 1 << 18
# A chunk's rows take their steps in place while more than 1 / _IN_PLACE of them still move
# (measured: gathering a smaller share costs less than a step of all rows), then gathered.
_IN_PLACE = 2
# Evaluations after which an open 1.5-entmax row falls back to sorting.
_ENTMAX_MAX_EVALS = 24
# Newton steps that start each 1.5-entmax search (see _entmax_search).
_ENTMAX_NEWTON = 2


def _compute_dtype(dtype: torch.dtype) -> torch.dtype:
    # Half types lose the support decision and the prefix sums; float32 is enough and float64
    # inputs keep their precision.
    return torch.float64 if dtype == torch.float64 else torch.float32


def _check_scores(z: torch.Tensor, name: str) -> None:
    if not isinstance(z, torch.Tensor):
        raise TypeError(f"{name}: z must be a torch.Tensor, got {type(z).__name__}")
    if not z.is_floating_point():
        raise TypeError(f"{name}: z must have a floating dtype, got {z.dtype}")
    if z.dim() == 0:
        raise ValueError(f"{name}: z must have at least one dimension, got a 0-d tensor")


def _normalize_dim(dim: int, ndim: int, name: str) -> int:
    if isinstance(dim, bool) or not isinstance(dim, numbers.Integral):
        raise TypeError(f"{name}: dim must be an int, got {type(dim).__name__}")
    dim = int(dim)
    if not -ndim <= dim < ndim:
        raise IndexError(f"{name}: dim {dim} is out of range for a tensor with {ndim} dimension(s)")
    # Negative dims stay valid when a vmap rule prepends the batch dimension.
    return dim - ndim if dim >= 0 else dim


def _apply_mask(z: torch.Tensor, mask: Optional[torch.Tensor], name: str) -> torch.Tensor:
    if mask is None:
        return z
    if not isinstance(mask, torch.Tensor) or mask.dtype != torch.bool:
        got = mask.dtype if isinstance(mask, torch.Tensor) else type(mask).__name__
        raise TypeError(f"{name}: mask must be a bool tensor (True = may be attended), got {got}")
    try:
        shape = torch.broadcast_shapes(mask.shape, z.shape)
    except RuntimeError:
        shape = None
    if shape != z.shape:
        raise ValueError(
            f"{name}: mask of shape {tuple(mask.shape)} does not broadcast to z of shape "
            f"{tuple(z.shape)}"
        )
    # -inf is the in-band "not attendable" marker every normalizer already honours; `where`
    # also routes a zero gradient to the masked scores.
    return torch.where(mask, z, float("-inf"))


def _raise_bad_scores(m: torch.Tensor, name: str) -> None:
    """Raise the precise error for rows whose maximum is NaN or +inf (slow path only)."""
    if bool(torch.isnan(m).any()):
        raise ValueError(f"{name}: z contains NaN in an unmasked entry")
    if bool(torch.isposinf(m).any()):
        raise ValueError(f"{name}: z contains +inf in an unmasked entry")


def _transforms_active() -> bool:
    # Only backward and jvp can run inside a functorch transform: the explicit vmap rules
    # hand forward the plain physical tensors.
    return torch._C._are_functorch_transforms_active()


def _rowsum(x: torch.Tensor, dim: int) -> torch.Tensor:
    """Sum over ``dim`` with keepdim.

    On CPU a reduction over a short contiguous last dimension runs a slow per-row loop (a
    (32768, 7) float32 sum costs ~6x an elementwise op); a matrix-vector product with ones
    streams through memory instead.  Inside functorch transforms (a vmapped backward) the
    plain reduction is used, since it needs no reshape of a batched tensor.
    """
    k = x.shape[dim]
    if dim == -1 and x.dim() >= 2 and not _transforms_active():
        ones = torch.ones(k, dtype=x.dtype, device=x.device)
        return torch.mv(x.reshape(-1, k), ones).view(*x.shape[:-1], 1)
    return x.sum(dim, keepdim=True)


def _row_max(z: torch.Tensor, dim: int, name: str) -> torch.Tensor:
    """Row maximum with -inf (all-masked) rows mapped to a finite value, after validation.

    NaN propagates through ``amax`` and +inf becomes the maximum, so checking the row maxima
    (``K`` times smaller than ``z``) detects every bad unmasked entry.
    """
    return _checked_max(z.amax(dim, keepdim=True), name)


def _capturing() -> bool:
    """Inside a CUDA graph capture: no host sync allowed, so no value checks."""
    return torch.cuda.is_available() and torch.cuda.is_current_stream_capturing()


def _checked_max(m: torch.Tensor, name: str) -> torch.Tensor:
    """Validate row maxima (see :func:`_row_max`) and map all -inf rows to the lowest float."""
    lowest = torch.finfo(m.dtype).min
    m = m.clamp_min_(lowest)  # NaN survives clamp; an all -inf row now subtracts to -inf
    if _capturing():  # a CUDA graph cannot read values back: the checks are skipped there
        return m
    total = float(m.sum())
    if not math.isfinite(total):
        # Either a bad entry, or a harmless overflow of the sum of huge finite maxima.
        _raise_bad_scores(m, name)
    return m


def _fold_max(x: torch.Tensor, out: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Row maxima (keepdim) of a ``(rows, K)`` matrix, NaN propagating.

    On CPU ``amax`` over a last dimension that is not a multiple of 32 floats runs a slow
    per-row loop (``(131072, 31)`` costs ~2x ``torch.softmax``); folding the rows onto
    themselves with ``torch.maximum`` of two overlapping halves (the maximum does not mind an
    entry counted twice) is an elementwise pass on half the data each time.
    """
    k = x.shape[1]
    while k > 8 and k % 32:
        h = (k + 1) // 2
        x = torch.maximum(x[:, :h], x[:, k - h :])
        k = h
    return torch.amax(x, -1, keepdim=True, out=out) if out is not None else x.amax(-1, True)


def _count(indicator: torch.Tensor, ones: torch.Tensor) -> torch.Tensor:
    """Row sums of a 0/1 matrix as a column: exact integers, so the matrix-vector product's
    batch-dependent rounding (see :func:`_rowsum`) cannot show and the result is row-local."""
    return torch.mv(indicator, ones).unsqueeze(1)


def _check_gamma_float(gamma: float, name: str) -> float:
    if isinstance(gamma, bool) or not isinstance(gamma, numbers.Real):
        raise TypeError(f"{name}: gamma must be a float or a tensor, got {type(gamma).__name__}")
    gamma = float(gamma)
    if not math.isfinite(gamma):
        raise ValueError(f"{name}: gamma must be finite, got {gamma}")
    if gamma <= 0:
        raise ValueError(f"{name}: gamma must be > 0, got {gamma}")
    return gamma


def _check_gamma_tensor(gamma: torch.Tensor, z: torch.Tensor, dim: int, name: str) -> None:
    if not gamma.is_floating_point():
        raise TypeError(f"{name}: gamma must have a floating dtype, got {gamma.dtype}")
    if not bool(torch.isfinite(gamma).all()):
        raise ValueError(f"{name}: gamma must be finite, got a tensor with non-finite entries")
    if bool((gamma <= 0).any()):
        raise ValueError(f"{name}: gamma must be > 0, got a tensor with min {float(gamma.min())}")
    try:
        shape = torch.broadcast_shapes(gamma.shape, z.shape)
    except RuntimeError:
        shape = None
    along = gamma.shape[dim] if gamma.dim() >= -dim else 1
    if shape != z.shape or along != 1:
        raise ValueError(
            f"{name}: gamma of shape {tuple(gamma.shape)} must broadcast to z of shape "
            f"{tuple(z.shape)} with size 1 along dim {dim} (one gamma per row)"
        )


def _vmap_move(info, in_dims, z, gamma):
    """Physical tensors of a vmap rule with the batch dimension first (shared by all rules)."""
    z_bdim, gamma_bdim = in_dims[0], in_dims[1]
    z_logical_ndim = z.dim() - (0 if z_bdim is None else 1)
    if z_bdim is None:
        z = z.unsqueeze(0).expand(info.batch_size, *z.shape)
    else:
        z = z.movedim(z_bdim, 0)
    if isinstance(gamma, torch.Tensor) and gamma_bdim is not None:
        gamma = gamma.movedim(gamma_bdim, 0)
        # Pad the logical part of gamma so that it still broadcasts from the right against z.
        pad = z_logical_ndim - (gamma.dim() - 1)
        if pad > 0:
            gamma = gamma.reshape(gamma.shape[0], *([1] * pad), *gamma.shape[1:])
    return z, gamma


def _prepare_and_apply(
    fn_cls: type,
    z: torch.Tensor,
    gamma: Optional[GammaLike],
    dim: int,
    mask: Optional[torch.Tensor],
    name: str,
) -> torch.Tensor:
    """The preamble every public normalizer shares, then ``fn_cls.apply(z, gamma, dim, name)``.

    Checks ``z`` and ``dim`` (made negative), a float ``gamma`` (``None``: the normalizer has no
    temperature; a tensor one is checked inside the Function, where vmap shows its values),
    turns ``mask`` into ``-inf`` scores, and answers an empty ``z`` with zeros.
    """
    _check_scores(z, name)
    dim = _normalize_dim(dim, z.dim(), name)
    if gamma is not None and not isinstance(gamma, torch.Tensor):
        gamma = _check_gamma_float(gamma, name)
    z = _apply_mask(z, mask, name)
    if z.numel() == 0:
        return torch.zeros_like(z)
    # Only a call that records a graph needs the forward's by-products for the backward.
    token = _GRAPH.set(torch.is_grad_enabled() or _transforms_active())
    try:
        return fn_cls.apply(z, gamma, dim, name)
    finally:
        _GRAPH.reset(token)


# Whether the current call may need a backward (see _keep_aux); forward itself always runs
# with grad mode off.
_GRAPH: contextvars.ContextVar[bool] = contextvars.ContextVar("_GRAPH", default=True)


def _keep_aux(z: torch.Tensor) -> bool:
    """Whether a forward should keep its by-products for the backward (see _SimplexFn)."""
    return z.requires_grad and _GRAPH.get()


def _scaled(gamma: Optional[GammaLike]) -> bool:
    return isinstance(gamma, torch.Tensor) or (gamma is not None and gamma != 1.0)


def _row_chunks(n_rows: int, k: int):
    """Row ranges of about ``_CHUNK`` entries each.

    The first pass of a long-row path (maximum, shift, support, counts) streams through the
    rows once per operation; on a chunk that stays in the CPU's cache, where a whole critic
    batch (``131072 x 31`` floats, 16 MB per buffer) would stream from memory every time, and
    its temporaries stay small enough to be reused from the heap instead of faulting in fresh
    pages on every call.
    """
    step = max(1, _CHUNK // max(k, 1))
    for start in range(0, n_rows, step):
        yield start, min(start + step, n_rows)
