"""Attention normalizers: softmax, (γ-)sparsemax and 1.5-entmax, each over one dimension.

Every normalizer maps the scores ``z`` along ``dim`` onto the probability simplex:

* :func:`masked_softmax` -- ``softmax(z)``, dense.
* :func:`gamma_sparsemax` -- ``sparsemax(z / gamma)``, the Euclidean projection of ``z / gamma``
  onto the simplex (Martins & Astudillo, 2016; the SparseMAAC critic).  Smaller ``gamma`` is
  sparser: the output is one-hot once ``gamma`` is at most the gap between the two largest
  scores.  :func:`sparsemax` is the ``gamma = 1`` case.
* :func:`entmax15` -- 1.5-entmax (Peters, Niculae & Martins, 2019),
  ``p_i = [z_i / 2 - tau]_+ ** 2`` with ``tau`` chosen so that ``sum(p) = 1``.

Conventions shared by all of them:

* ``mask`` (boolean, broadcastable to ``z``; True = may be attended) and ``-inf`` scores both
  mean "not attendable": such entries get exactly 0 and a zero gradient.  A row with nothing
  attendable returns all zeros (never NaN) with a zero gradient.
* NaN or ``+inf`` in an attendable entry, and a ``gamma`` that is not a finite positive number,
  raise :class:`ValueError`.  These checks read tensor values, which a ``torch.vmap`` batch
  cannot do from Python; they therefore live inside the custom ``autograd.Function`` forward,
  which (thanks to an explicit ``vmap`` rule that forwards the physical batch to the same
  Function) always runs on plain tensors.  So the checks also hold inside ``torch.vmap`` and
  ``torch.func`` transforms.
* ``float64`` is computed in ``float64``; ``float32``, ``bfloat16`` and ``float16`` in
  ``float32``; the result has the input dtype.
* Gradients are closed form (no autograd through a sort or an iteration).  The Jacobians
  are symmetric: ``(diag(s) - s s^T / |s|) / gamma`` for γ-sparsemax (``s`` = support
  indicator) and ``diag(r) - r r^T / sum(r)`` with ``r = sqrt(p)`` for 1.5-entmax.  Forward-mode
  (``torch.func.jvp``/``jacfwd``) is implemented too.

None of them sorts on the paths the critic takes.  γ-sparsemax finds ``tau`` by Michelot's
support-shrinking iteration (Newton's method on the piecewise-linear ``f(tau) = sum(max(u -
tau, 0)) - 1`` started below the root), which reaches the exact root in at most ``K`` steps
per row and usually in one or two.  A row stops when its support did not change in the last
step: the ``tau`` just computed is then the exact closed form ``(sum_{support} u - 1) /
|support|``, and it is never touched again, so a row's result does not depend on the other
rows of the batch.  Rows still moving are gathered into a smaller matrix, so late steps cost
little.  1.5-entmax searches ``tau`` the same way for ``f(tau) = sum(max(x - tau, 0) ** 2) - 1``
(Newton's steps from below, then closed forms on the current support, alternating around the
root) and stops when a closed form's support has the size it was computed from: ``tau`` is
then the exact closed form on the final support, as in Peters et al.'s sort-based algorithm
(kept for rows of fewer than 6 entries and as a fallback).  For the critic's short rows (``K =
N - 1``) these are a handful of elementwise passes; ``torch.sort`` on CPU is several times
slower than ``torch.softmax`` at these shapes.  Long rows (``K >= 16``: ``N = 32`` agents) are
processed in cache-sized chunks, with row maxima from folded halves (``amax`` over a row of 31
floats is slow on CPU), and their backward runs on the fused softmax-backward kernel
(``J g = c q (g - sum(q g))`` for a distribution ``q`` kept from the forward); softmax itself
is ``torch.softmax`` there, with one sum over its output to detect bad and all-masked rows.

Config names map to normalizers through one registry: :func:`register_normalizer` declares a
name, its function and the keyword arguments it takes (with defaults and a validator);
:func:`make_normalizer` builds one from a name and options, :func:`normalizer_spec` and
:func:`normalizer_names` read the registry.  The three above are registered here as
``"softmax"``, ``"sparsemax"`` (with ``gamma``) and ``"entmax15"``.
"""

from __future__ import annotations

import contextvars
import inspect
import math
import numbers
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Callable, Mapping, Optional, Union

import torch

__all__ = [
    "gamma_sparsemax",
    "sparsemax",
    "entmax15",
    "masked_softmax",
    "make_normalizer",
    "NormalizerSpec",
    "register_normalizer",
    "unregister_normalizer",
    "normalizer_spec",
    "normalizer_names",
]

GammaLike = Union[float, torch.Tensor]


# --------------------------------------------------------------------------------------------
# shared helpers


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


# --------------------------------------------------------------------------------------------
# the autograd.Function scaffolding shared by every normalizer


_AUX = "_simplex_fn_aux"  # attribute carrying forward's by-products to setup_context


class _SimplexFn(torch.autograd.Function):
    """A normalizer along one dimension as an ``autograd.Function``; one subclass per normalizer.

    ``apply(z, gamma, dim, name)``: ``gamma`` is ``None`` for a normalizer without a temperature,
    a float, or a tensor (one value per row, differentiable); ``dim`` is negative; ``name``
    prefixes the error messages.  This class owns what all of them share: the compute dtype
    (:func:`_compute_dtype`), saving ``p`` (and a tensor ``gamma``), backward (with
    ``dL/dgamma`` for a tensor ``gamma``), forward-mode ``jvp``, and the ``vmap`` rule, which
    hands the physical batch to the same Function so that ``forward`` and its value checks
    always see plain tensors.

    A subclass supplies its math, everything in the compute dtype (``pc`` is the saved output):

    * ``_forward(z, gamma, dim, name) -> p``, or ``(p, aux)`` with ``aux`` a tuple of tensors
      that the forward computed anyway and the backward can use instead of recomputing them
      from ``p`` (a support indicator, ``sqrt(p)``); they are saved with ``p``.
    * ``_jvp(pc, v, gamma, dim) -> J v``, out of place.  The Jacobians are symmetric, so by
      default it is the backward ``J^T g`` too.
    * Optionally ``_vjp(pc, g, gamma, dim)``: the backward inside functorch transforms (a
      vmapped backward: jacrev, vmap of grad), where ``out=`` has no batching rule and an
      in-place op fails when its target is less batched than its operand, and in a double
      backward (``create_graph=True``).  Default ``_jvp``.
    * Optionally ``_vjp_inplace(pc, g, gamma, dim)``: the backward everywhere else, free to
      work in place on its own temporaries (never on ``pc`` or ``g``).  Default ``_vjp``.
    * With an ``aux``: ``_vjp_aux(pc, g, gamma, dim, aux)``, the backward outside functorch
      transforms when the forward left an ``aux`` (free to work in place like
      ``_vjp_inplace``).  Inside transforms only the plain tensors of the outermost level
      see it, so the hooks above must not need it.
    * With a tensor ``gamma``: ``_gamma_vjp(pc, g, gamma, dim)``, ``dL/dgamma`` per row, and
      ``_gamma_jvp(out, pc, gamma, gamma_t, dim)``, ``out`` plus gamma's tangent.

    ``forward``, ``backward``, ``jvp`` and ``vmap`` are classmethods (as in the ``entmax``
    package's bisection Functions) so that they reach the subclass's hooks; torch calls them
    through the class, exactly like the usual staticmethods.  ``aux`` travels from
    ``forward`` to ``setup_context`` as an attribute of the output, which torch hands from
    one to the other unchanged (setup_context runs right after forward, with or without
    grad mode) and which ``setup_context`` removes again.
    """

    @staticmethod
    def _forward(z, gamma, dim, name):
        raise NotImplementedError

    @staticmethod
    def _jvp(pc, v, gamma, dim):
        raise NotImplementedError

    @classmethod
    def _vjp(cls, pc, g, gamma, dim):
        return cls._jvp(pc, g, gamma, dim)

    @classmethod
    def _vjp_inplace(cls, pc, g, gamma, dim):
        return cls._vjp(pc, g, gamma, dim)

    @staticmethod
    def _vjp_aux(pc, g, gamma, dim, aux):
        raise NotImplementedError

    @staticmethod
    def _gamma_vjp(pc, g, gamma, dim):
        raise NotImplementedError

    @staticmethod
    def _gamma_jvp(out, pc, gamma, gamma_t, dim):
        raise NotImplementedError

    @classmethod
    def forward(cls, z, gamma, dim, name):
        cdt = _compute_dtype(z.dtype)
        if isinstance(gamma, torch.Tensor):
            _check_gamma_tensor(gamma, z, dim, name)
            gamma = gamma.to(cdt)
        out = cls._forward(z.to(cdt), gamma, dim, name)
        aux = None
        if isinstance(out, tuple):
            out, aux = out
        p = out.to(z.dtype)
        if aux is not None:
            setattr(p, _AUX, aux)
        return p

    @staticmethod
    def setup_context(ctx, inputs, output):
        _, gamma, dim, _ = inputs
        aux = getattr(output, _AUX, None) or ()
        if aux:
            delattr(output, _AUX)
        ctx.dim = dim
        ctx.gamma_is_tensor = isinstance(gamma, torch.Tensor)
        if ctx.gamma_is_tensor:
            ctx.gamma_shape = gamma.shape
            ctx.gamma_dtype = gamma.dtype
            ctx.save_for_backward(output, gamma, *aux)
            ctx.save_for_forward(output, gamma)
        else:
            ctx.gamma = gamma
            ctx.save_for_backward(output, *aux)
            ctx.save_for_forward(output)

    @staticmethod
    def _saved(ctx):
        """``(p, gamma)`` in the compute dtype, ``p``'s own dtype, and the saved ``aux``."""
        saved = ctx.saved_tensors
        n = 1 + ctx.gamma_is_tensor
        p, gamma = saved[0], saved[1] if ctx.gamma_is_tensor else ctx.gamma
        aux = tuple(saved[n:]) or None
        cdt = _compute_dtype(p.dtype)
        if isinstance(gamma, torch.Tensor):
            gamma = gamma.to(cdt)
        return p.to(cdt), gamma, p.dtype, aux

    @classmethod
    def backward(cls, ctx, grad):
        pc, gamma, dtype, aux = cls._saved(ctx)
        g = grad.to(pc.dtype)
        dz = dgamma = None
        if ctx.needs_input_grad[0]:
            if _transforms_active() or torch.is_grad_enabled():
                # A vmapped backward, or a double backward (create_graph=True): out of place,
                # and through p (aux carries no graph).
                dz = cls._vjp(pc, g, gamma, ctx.dim)
            elif aux is not None:
                dz = cls._vjp_aux(pc, g, gamma, ctx.dim, aux)
            else:
                dz = cls._vjp_inplace(pc, g, gamma, ctx.dim)
            dz = dz.to(dtype)
        if ctx.needs_input_grad[1]:
            per_row = cls._gamma_vjp(pc, g, gamma, ctx.dim)
            dgamma = per_row.sum_to_size(ctx.gamma_shape).to(ctx.gamma_dtype)
        return dz, dgamma, None, None

    @classmethod
    def jvp(cls, ctx, z_t, gamma_t, _dim_t, _name_t):
        pc, gamma, dtype, _ = cls._saved(ctx)  # saved for forward: p (and gamma), no aux
        if z_t is None:
            out = torch.zeros_like(pc)
        else:
            out = cls._jvp(pc, z_t.to(pc.dtype), gamma, ctx.dim)
        if gamma_t is not None and ctx.gamma_is_tensor:
            out = cls._gamma_jvp(out, pc, gamma, gamma_t.to(pc.dtype), ctx.dim)
        return out.to(dtype)

    @classmethod
    def vmap(cls, info, in_dims, z, gamma, dim, name):
        z, gamma = _vmap_move(info, in_dims, z, gamma)
        return cls.apply(z, gamma, dim, name), 0


# --------------------------------------------------------------------------------------------
# γ-sparsemax


def _michelot(u: torch.Tensor) -> torch.Tensor:
    """Exact sparsemax of the rows of ``u`` (shape (rows, K), each row's maximum 0 or -inf).

    tau is the root of the piecewise-linear f(tau) = sum(max(u - tau, 0)) - 1.  Any subset S
    of a row gives a lower bound (sum_S u - 1) / |S|; the whole row and the top entry alone
    (u = 0) are free.  Newton's method from below (Michelot's algorithm) then moves up, only
    shrinking the support, and never overshoots; once a step leaves the support unchanged, the
    tau just computed is the closed form (sum_S u - 1) / |S| on the final support, i.e. exact.
    Each row converges in at most K steps, most in one or two; rows still moving are gathered
    into a smaller matrix once they are at most half of it, so late steps are cheap.
    """
    k = u.shape[1]
    ones = torch.ones(k, dtype=u.dtype, device=u.device)

    def rowsum(x):  # see _rowsum: a matrix-vector product beats a short-row reduction
        return torch.mv(x, ones).unsqueeze(1)

    tau = rowsum(u).sub_(1.0).div_(k).clamp_min_(-1.0)
    # r and ind are reused by every step: fresh large tensors cost page faults.
    r = torch.sub(u, tau).clamp_min_(0.0)
    ind = torch.sign(r)
    cnt = rowsum(ind)  # support sizes as floats (exact integers)
    out, rows, frozen = r, None, None
    for _ in range(k + 1):
        # cnt is compared below, so the clamp (for rows with nothing left) is out of place.
        step = rowsum(r).sub_(1.0).div_(cnt.clamp_min(1.0))
        if frozen is not None:
            # Converged rows keep their tau bit for bit, so a row's result does not depend on
            # which other rows share the batch (vmap equals a loop exactly).
            step.mul_(frozen)
        tau.add_(step)
        torch.sub(u, tau, out=r).clamp_min_(0.0)
        new_cnt = rowsum(torch.sign(r, out=ind))
        moving = new_cnt != cnt
        n_moving = int(moving.sum())
        if n_moving == 0:
            break
        if 2 * n_moving <= r.shape[0]:
            if rows is not None:
                out.index_copy_(0, rows, r)
            keep = moving.view(-1).nonzero().view(-1)
            rows = keep if rows is None else rows.index_select(0, keep)
            u, tau, r = u.index_select(0, keep), tau.index_select(0, keep), r.index_select(0, keep)
            ind, cnt, frozen = torch.empty_like(r), new_cnt.index_select(0, keep), None
        else:
            frozen, cnt = moving.to(u.dtype), new_cnt
    if rows is not None:
        out.index_copy_(0, rows, r)
    return out


def _michelot_step(r: torch.Tensor, s: torch.Tensor, cnt: torch.Tensor, step: torch.Tensor):
    """One step of Michelot's iteration in place on ``(rows, K)`` matrices.

    ``r = max(u - tau, 0)`` for a lower bound ``tau`` of each row's threshold (``u`` the scores
    in units where the row must sum to 1), ``cnt`` the sizes of its support, ``step >= 0`` the
    closed form on that support minus ``tau`` (zero for rows that are done, which then keep
    their values bit for bit).  The step moves tau up by ``step`` (still a lower bound) as ``r <-
    max(r - step, 0)``, refreshes ``s`` (the support indicator) and ``cnt``, and returns the rows
    still moving and their next step.  A row is done when its support stopped shrinking, or
    after a step from a support of at most two entries (the smaller entry of a pair above a
    lower bound always stays above the pair's closed form, so that step is exact).  Everything
    is row-local: sums over the last dimension and counts, which are exact integers.
    """
    r.sub_(step).clamp_min_(0.0)
    ones = torch.ones(r.shape[1], dtype=r.dtype, device=r.device)
    new_cnt = _count(torch.ceil(r, out=s), ones)  # ceil is the indicator on [0, 1]
    moving = (new_cnt != cnt) & (cnt > 2)
    cnt.copy_(new_cnt)
    return moving, _michelot_next(r, cnt)


def _michelot_next(r: torch.Tensor, cnt: torch.Tensor) -> torch.Tensor:
    """The closed form on each row's current support, relative to the current ``tau``."""
    return r.sum(-1, keepdim=True).sub_(1.0).div_(cnt.clamp_min(1.0)).clamp_min_(0.0)


def _michelot_gathered(r: torch.Tensor, cnt: torch.Tensor, step: torch.Tensor) -> None:
    """Finish Michelot's iteration (see :func:`_michelot_step`) in place on rows that all still
    move, gathering the rows still moving into a smaller matrix whenever they are at most half
    of it; it ends within ``K`` steps, as each step that does not end a row shrinks its
    support."""
    rows = None  # indices into r of the rows of (rr, cc) once gathered
    rr, cc, ss = r, cnt, torch.empty_like(r)
    moving = None
    for _ in range(r.shape[1] + 1):
        if moving is not None:
            n_moving = int(moving.sum())
            if n_moving == 0:
                break
            if 2 * n_moving <= rr.shape[0]:
                if rows is not None:
                    _put_rows(rows, (r, rr), (cnt, cc))
                keep = moving.view(-1).nonzero().view(-1)
                rows = keep if rows is None else rows.index_select(0, keep)
                rr, cc, step = rr.index_select(0, keep), cc.index_select(0, keep), step[keep]
                ss = ss[: keep.numel()]
            else:
                step.mul_(moving)
        moving, step = _michelot_step(rr, ss, cc, step)
    if rows is not None:
        _put_rows(rows, (r, rr), (cnt, cc))


def _put_rows(rows: torch.Tensor, *pairs) -> None:
    """``full[rows] = part`` for each ``(full, part)`` pair whose ``full`` is not ``None``."""
    for full, part in pairs:
        if full is not None:
            full.index_copy_(0, rows, part)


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


def _sparsemax_long(z2: torch.Tensor, gamma: GammaLike, name: str, keep_support: bool):
    """Sparsemax of the rows of ``z2 / gamma`` (``gamma`` a float or a ``(rows, 1)`` tensor),
    for long rows, without sorting, exact: ``p``, or with ``keep_support`` ``(p, q, cnt)``: the
    uniform distribution ``q = s / |s|`` on each row's support ``s`` and the support sizes, for
    the backward.

    ``u = (z - max) / gamma`` has its top entry at exactly 0, so the threshold lies in
    ``[-1, 0)`` and ``tau0 = -1`` is a lower bound: one pass gives ``r = max(u + 1, 0)``, its
    support and the first closed form, and rows with a single entry there (one-hot rows, the
    common case for small gamma) are done.  The others take Michelot's steps
    (:func:`_michelot_step`): in place on their chunk while more than half of it moves,
    then gathered.
    """
    n_rows, k = z2.shape
    p = torch.empty_like(z2)
    chunk = max(1, _CHUNK // k)
    supp = torch.empty_like(z2) if keep_support else None
    s_buf = torch.empty_like(z2[:chunk])
    cnt = z2.new_empty(n_rows, 1)
    top = z2.new_empty(n_rows, 1)
    ones = torch.ones(k, dtype=z2.dtype, device=z2.device)
    # (z - max) / gamma as a product with 1 / gamma (a division costs twice as much on CPU);
    # the top entry is 0 either way, so the one-hot rows stay exactly one-hot.
    inv = 1.0 / gamma if isinstance(gamma, torch.Tensor) or gamma != 1.0 else None
    open_rows = []
    for a, b in _row_chunks(n_rows, k):
        r, s, c = p[a:b], s_buf[: b - a], cnt[a:b]
        m = _fold_max(z2[a:b], out=top[a:b]).clamp_min_(torch.finfo(z2.dtype).min)
        torch.sub(z2[a:b], m, out=r)
        if inv is not None:
            r.mul_(inv[a:b] if isinstance(inv, torch.Tensor) else inv)
        r.add_(1.0).clamp_min_(0.0)
        # ceil(r) is the support indicator (0 <= r <= 1), and faster than sign on CPU.
        torch.mv(torch.ceil(r, out=s), ones, out=c.view(-1))
        moving, step = c >= 2, None  # a single entry (the top, at exactly 1) is the answer
        while True:
            n_moving = int(moving.sum())
            if _IN_PLACE * n_moving <= b - a:
                break
            step = _michelot_next(r, c) if step is None else step
            moving, step = _michelot_step(r, s, c, step.mul_(moving))
        if keep_support:
            torch.div(s, c.clamp_min(1.0), out=supp[a:b])
        if n_moving:
            open_rows.append(moving.view(-1).nonzero().view(-1) + a)
    _checked_max(top, name)  # raises for NaN or +inf scores (the work above is discarded)
    if open_rows:
        rows = torch.cat(open_rows)
        rr, cc = p.index_select(0, rows), cnt.index_select(0, rows)
        _michelot_gathered(rr, cc, _michelot_next(rr, cc))
        p.index_copy_(0, rows, rr)
        cnt.index_copy_(0, rows, cc)
        if keep_support:
            supp.index_copy_(0, rows, rr.ceil_().div_(cc.clamp_min(1.0)))
    return (p, supp, cnt) if keep_support else p


def _sparsemax_forward(z: torch.Tensor, gamma: GammaLike, dim: int, name: str):
    # The iteration works on a (rows, K) matrix: row sums are matrix-vector products and the
    # still-moving rows are gathered by index.
    moved = z.movedim(dim, -1)
    k = moved.shape[-1]
    z2 = moved.reshape(-1, k)
    if isinstance(gamma, torch.Tensor):
        row_shape = list(z.shape)
        row_shape[dim] = 1
        gamma = torch.broadcast_to(gamma, row_shape).movedim(dim, -1).reshape(-1, 1)
    if k >= _SPARSEMAX_LONG_ROWS:
        if dim == -1 and _keep_aux(z):
            p, supp, cnt = _sparsemax_long(z2, gamma, name, True)
            return p.view(z.shape), (supp.view(z.shape), cnt.view(*z.shape[:-1], 1))
        p = _sparsemax_long(z2, gamma, name, False).view(moved.shape).movedim(-1, dim)
        return p if dim == -1 else p.contiguous()
    m = _row_max(z2, -1, name)
    u = z2 - m
    if isinstance(gamma, torch.Tensor) or gamma != 1.0:
        u.div_(gamma)
    p = _michelot(u).view(moved.shape).movedim(-1, dim)
    return p if dim == -1 else p.contiguous()


def _support_mean(pc: torch.Tensor, g: torch.Tensor, dim: int):
    """Support indicator ``s``, ``g * s`` and the mean of ``g`` over the support, per row."""
    s = torch.sign(pc)  # support indicator, since p >= 0
    cnt = _rowsum(s, dim).clamp_min_(1.0)
    gs = g * s
    gbar = _rowsum(gs, dim).div_(cnt)
    return s, gs, gbar


class _GammaSparsemaxFn(_SimplexFn):
    """γ-sparsemax; ``J = (diag(s) - s s^T / |s|) / gamma`` with ``s`` the support indicator."""

    @staticmethod
    def _forward(z, gamma, dim, name):
        return _sparsemax_forward(z, gamma, dim, name)

    @staticmethod
    def _jvp(pc, v, gamma, dim):
        supp = pc > 0
        cnt = supp.sum(dim, keepdim=True).clamp_min_(1)
        vs = torch.where(supp, v, 0.0)
        return torch.where(supp, vs - vs.sum(dim, keepdim=True) / cnt, 0.0) / gamma

    @staticmethod
    def _vjp(pc, g, gamma, dim):
        s, _, gbar = _support_mean(pc, g, dim)
        dz = (g - gbar) * s
        return dz / gamma if _scaled(gamma) else dz

    @staticmethod
    def _vjp_inplace(pc, g, gamma, dim):
        s, gs, gbar = _support_mean(pc, g, dim)
        dz = torch.sub(g, gbar, out=gs).mul_(s)
        return dz.div_(gamma) if _scaled(gamma) else dz

    @staticmethod
    def _vjp_aux(pc, g, gamma, dim, aux):
        # The long-row forward's q = s / |s| (uniform on the support) and |s|:
        # (g - mean_s(g)) s = |s| q (g - sum(q g)), the softmax backward at q (one fused
        # kernel instead of four passes), times |s| / gamma.
        q, cnt = aux
        dz = torch._softmax_backward_data(g, q, -1, q.dtype)
        scale = cnt.div(gamma) if _scaled(gamma) else cnt
        return dz.mul_(scale)

    @staticmethod
    def _gamma_vjp(pc, g, gamma, dim):
        # dL/dgamma = -(1/gamma) sum_i (g_i - gbar) u_i over the support, and u_i = p_i + tau
        # there with sum(g_i - gbar) = 0, so the huge or -inf scores never enter.
        _, _, gbar = _support_mean(pc, g, dim)
        return _rowsum(g * pc, dim).sub_(gbar).div_(gamma).neg_()

    @staticmethod
    def _gamma_jvp(out, pc, gamma, gamma_t, dim):
        # dp/dgamma = -(p - s / |s|) / gamma, the same identity as in _gamma_vjp.
        supp = pc > 0
        cnt = supp.sum(dim, keepdim=True).clamp_min_(1)
        centred = pc - torch.where(supp, 1.0 / cnt, 0.0)
        return out - centred * (gamma_t / gamma)


def gamma_sparsemax(
    z: torch.Tensor,
    gamma: GammaLike = 1.0,
    dim: int = -1,
    mask: Optional[torch.Tensor] = None,
) -> torch.Tensor:
    """γ-sparsemax: ``sparsemax(z / gamma)`` along ``dim``.

    The Euclidean projection of ``z / gamma`` onto the probability simplex: ``p_i =
    max(z_i / gamma - tau, 0)`` with ``tau`` such that ``sum(p) = 1``.  Smaller ``gamma`` is
    sparser (one-hot once ``gamma`` is at most the gap between the two largest scores); once
    ``gamma > K (mean(z) - min(z))`` the support is full and the map is affine,
    ``p = 1/K + (z - mean(z)) / gamma``.

    Args:
        z: Scores, any floating dtype and shape (at least one dimension).
        gamma: Temperature, a positive finite float or a tensor that broadcasts against ``z``
            with size 1 along ``dim`` (one value per row), e.g. a learnable or annealed γ.
            Gradients flow to a tensor ``gamma``.
        dim: Dimension to normalize over.
        mask: Optional bool tensor broadcastable to ``z``; False entries are excluded (exactly
            0 with zero gradient).  A row with nothing left returns zeros.

    Returns:
        A tensor of the shape and dtype of ``z`` whose rows along ``dim`` lie on the simplex
        (or are all zero for fully masked rows).

    Raises:
        ValueError: ``gamma`` is not finite or not > 0; ``z`` has NaN or +inf in an unmasked
            entry; ``mask`` or ``gamma`` does not broadcast.
        TypeError: ``z``, ``mask`` or ``gamma`` has the wrong type.

    Example:
        >>> import torch
        >>> z = torch.tensor([[1.0, 0.5, -1.0]])
        >>> gamma_sparsemax(z, gamma=1.0)
        tensor([[0.7500, 0.2500, 0.0000]])
        >>> gamma_sparsemax(z, gamma=0.5)
        tensor([[1., 0., 0.]])
        >>> gamma_sparsemax(z, mask=torch.tensor([[False, True, True]]))
        tensor([[0., 1., 0.]])
    """
    return _prepare_and_apply(_GammaSparsemaxFn, z, gamma, dim, mask, "gamma_sparsemax")


def sparsemax(z: torch.Tensor, dim: int = -1, mask: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Sparsemax (Martins & Astudillo, 2016): the Euclidean projection of ``z`` onto the simplex.

    Same as :func:`gamma_sparsemax` with ``gamma = 1``.

    Args:
        z: Scores, any floating dtype and shape (at least one dimension).
        dim: Dimension to normalize over.
        mask: Optional bool tensor broadcastable to ``z``; False entries get exactly 0.

    Returns:
        A tensor like ``z`` whose rows along ``dim`` lie on the simplex (zeros if fully masked).

    Raises:
        ValueError: ``z`` has NaN or +inf in an unmasked entry, or ``mask`` does not broadcast.

    Example:
        >>> import torch
        >>> sparsemax(torch.tensor([0.2, 0.1, -2.0]))
        tensor([0.5500, 0.4500, 0.0000])
        >>> sparsemax(torch.tensor([[3.0], [1.0]]), dim=0)
        tensor([[1.],
                [0.]])
    """
    return _prepare_and_apply(_GammaSparsemaxFn, z, 1.0, dim, mask, "sparsemax")


# --------------------------------------------------------------------------------------------
# 1.5-entmax


def _entmax15_sorted(x: torch.Tensor, dim: int) -> torch.Tensor:
    """The exact sort-based 1.5-entmax threshold of Peters et al. on ``x = (z - max) / 2``
    (entries below -1 already clamped), as ``r = max(x - tau, 0)`` (so ``p = r ** 2``)."""
    xs, _ = torch.sort(x, dim=dim, descending=True)
    k = xs.shape[dim]
    shape = [1] * xs.dim()
    shape[dim] = k
    ks = torch.arange(1, k + 1, dtype=xs.dtype, device=xs.device).view(shape)
    csum = xs.cumsum(dim)
    mean = csum / ks
    # sum over the top k of (x - mean)^2, then the root of sum_{top k} (x - tau)^2 = 1 below mean
    ss = (xs * xs).cumsum(dim) - csum * mean
    delta = (1.0 - ss) / ks
    tau_k = mean - delta.clamp_min_(0.0).sqrt_()
    support = (tau_k <= xs).sum(dim, keepdim=True)
    tau = tau_k.gather(dim, support - 1)
    return (x - tau).clamp_min_(0.0)


def _entmax15_forward(z: torch.Tensor, dim: int, name: str):
    k = z.shape[dim]
    if k >= _ENTMAX_LONG_ROWS:
        moved = z.movedim(dim, -1)
        if dim == -1 and _keep_aux(z):
            # The backward's r = sqrt(p): as the softmax backward's q = r / sum(r) and sum(r)
            # where its fused kernel is fast (long rows), else r itself.
            kind = "q" if k >= _SOFTMAX_LONG_ROWS else "r"
            p, aux = _entmax15_long(moved.reshape(-1, k), name, kind)
            return p.view(z.shape), tuple(t.view(*z.shape[:-1], -1) for t in aux)
        p, _ = _entmax15_long(moved.reshape(-1, k), name, None)
        p = p.view(moved.shape).movedim(-1, dim)
        return p if dim == -1 else p.contiguous()
    m = _row_max(z, dim, name)
    # x = z/2 - max(z/2).  tau >= -1 always (the top entry alone already has mass 0 - tau <= 1),
    # so entries below -1 never enter the support; clamping them to -2 changes nothing but
    # turns -inf into a finite number and keeps the prefix variances free of cancellation.
    r = _entmax15_sorted((z - m).mul_(0.5).clamp_min_(-2.0), dim)
    # An all-masked row was clamped to a constant and would come out uniform.
    dead = m <= torch.finfo(m.dtype).min
    if bool(dead.any()):
        r.masked_fill_(dead, 0.0)
    p = r * r
    # sqrt(p) = r exactly (sqrt of a rounded square), and torch.sqrt is slow on CPU when many
    # entries are 0: the backward takes r from here.
    return (p, (r,)) if _keep_aux(z) else p


def _entmax_stats(r: torch.Tensor, s: torch.Tensor, ones: torch.Tensor):
    """Support size, sum and sum of squares of the rows of ``r >= 0`` (``s``: scratch)."""
    c = torch.mv(torch.ceil(r, out=s), ones).unsqueeze(1)  # ceil = sign on [0, 1], and faster
    s2 = torch.linalg.vector_norm(r, dim=-1, keepdim=True).square_()
    return c, r.sum(-1, keepdim=True), s2


def _entmax_next(d, c, s1, s2):
    """The next point of each row's search, as an offset ``d`` from ``tau0 = -1``.

    At the current point (support size ``c``, sums ``s1`` and ``s2`` of ``r`` and ``r ** 2``
    relative to it) the closed form on the current support solves ``c t^2 - 2 s1 t + s2 - 1 =
    0`` for its smaller root ``t`` (written without cancellation).  That point is exact when
    the support is the final one, which the next evaluation confirms by an unchanged support
    size.  A point below the threshold has a superset of the final support and its closed
    form lands above it (or has no root, when Newton's step on ``||r|| - 1``, which stays
    below, is taken instead); a point above has a subset, whose closed form lands below or
    exactly on it.  So the search alternates around the threshold, each closed form on a
    support nearer the final one.  Returns the next ``d``, whether it is a closed form, and
    whether the current point lies below the threshold.
    """
    q = s2 - 1.0
    disc = s1 * s1 - c * q
    closed = disc >= 0
    t = q / (disc.clamp_min(0.0).sqrt_().add_(s1))
    newton = (s2 - s2.sqrt()) / s1
    return d + torch.where(closed, t, newton), closed, q >= 0


def _entmax15_long(z2: torch.Tensor, name: str, aux: Optional[str]):
    """1.5-entmax ``p`` of the rows of ``z2`` for long rows, without sorting, exact, and the
    backward's tensors: ``(q, sum(r))`` with ``q = r / sum(r)`` for ``aux="q"``, ``(r,)`` for
    ``"r"``, ``()`` for ``None`` (``r = sqrt(p)``).

    ``x = (z - max) / 2`` has its top entry at exactly 0, so the threshold lies in ``[-1, 0)``
    and ``r0 = max(x + 1, 0)`` is the row relative to ``tau0 = -1``; every later point ``tau0 +
    d`` is evaluated as ``max(r0 - d, 0)``.  The search (see :func:`_entmax_next`) starts from
    the closed form on ``r0``'s support and certifies a row when a closed form's support has the
    size it was computed from; then ``tau`` is exactly the closed form on the final support.
    Rows with one entry in ``r0``'s support are done at once, rows with two after one step (their
    closed form is exact, as for sparsemax).  Each chunk of rows is searched in place while
    more than half of it is open; the open rows then continue gathered (again and again, each
    round taking at least one step), and a row still open after ``_ENTMAX_MAX_EVALS``
    evaluations (none in the tests; ties at the threshold could in principle keep a row
    alternating) is finished by the sort-based algorithm.  A row's path depends only on its
    own values, so results are row-local.
    """
    n_rows, k = z2.shape
    out = torch.empty_like(z2)
    if aux == "q":
        extra = (torch.empty_like(z2), z2.new_empty(n_rows, 1))
    else:
        extra = (torch.empty_like(z2),) if aux == "r" else ()
    top = z2.new_empty(n_rows, 1)
    chunk = max(1, _CHUNK // k)
    r0_buf, s_buf = torch.empty_like(z2[:chunk]), torch.empty_like(z2[:chunk])
    ones = torch.ones(k, dtype=z2.dtype, device=z2.device)
    lowest = torch.finfo(z2.dtype).min

    def finish(r, parts):
        """Write the backward's tensors for the rows of ``r`` into ``parts`` and square ``r``
        in place: ``p``."""
        if aux == "q":
            rsum = torch.sum(r, -1, keepdim=True, out=parts[1])
            torch.div(r, rsum.clamp_min(1.0), out=parts[0])  # sum(r) >= 1 on live rows
        elif aux == "r":
            parts[0].copy_(r)
        return r.mul_(r)

    def put(rows, r):
        """``finish`` gathered rows and scatter them to ``rows``."""
        parts = tuple(torch.empty_like(t[: r.shape[0]]) for t in extra)
        out.index_copy_(0, rows, finish(r, parts))
        for t, part in zip(extra, parts):
            t.index_copy_(0, rows, part)

    pending = []  # (rows of z2, their r0, search state) of rows still open
    for a, b in _row_chunks(n_rows, k):
        r0, r, s = r0_buf[: b - a], out[a:b], s_buf[: b - a]
        m = _fold_max(z2[a:b], out=top[a:b]).clamp_min_(lowest)
        torch.sub(z2[a:b], m, out=r0).mul_(0.5).add_(1.0).clamp_min_(0.0)
        left = _entmax_search(r0, r, s, ones, None)
        finish(r, tuple(t[a:b] for t in extra))  # the open rows are replaced below
        if left is not None:
            idx, state = left
            pending.append((idx + a, r0.index_select(0, idx), state))
    _checked_max(top, name)  # raises for NaN or +inf scores (the work above is discarded)
    while pending:
        rows = torch.cat([item[0] for item in pending])
        r0 = torch.cat([item[1] for item in pending])
        state = tuple(torch.cat(col) for col in zip(*(item[2] for item in pending)))
        pending = []
        spent = (state[-1] >= _ENTMAX_MAX_EVALS).view(-1)
        if bool(spent.any()):  # the sort-based algorithm finishes these
            idx = spent.nonzero().view(-1)
            put(rows.index_select(0, idx), _entmax15_sorted(r0.index_select(0, idx).sub_(1.0), -1))
            idx = (~spent).nonzero().view(-1)
            rows, r0 = rows.index_select(0, idx), r0.index_select(0, idx)
            state = tuple(t.index_select(0, idx) for t in state)
            if rows.numel() == 0:
                break
        r = torch.empty_like(r0)
        left = _entmax_search(r0, r, torch.empty_like(r0), ones, state)
        if left is not None:
            idx, state = left
            pending.append((rows.index_select(0, idx), r0.index_select(0, idx), state))
        put(rows, r)  # the open rows are replaced in a later round
    return out, extra


def _entmax_search(r0, r, s, ones, state):
    """Search the rows of ``r0`` (see :func:`_entmax15_long`) in place, with ``r`` holding each
    row at its current point: from the start (``state=None``), or from ``state`` (all rows
    open).  Stops once at most half the rows are open, or the open ones have used their
    evaluations; returns ``None`` when every row is done, else the open rows' indices and
    search state ``(d, c, s1, s2, evals)``."""
    n = r0.shape[0]
    if state is None:
        d = r0.new_zeros(n, 1)
        r.copy_(r0)
        c, s1, s2 = _entmax_stats(r, s, ones)
        evals = r0.new_ones(n, 1)
        done = c <= 1  # the top entry alone: r0 is the answer
        # Newton's steps on ||r|| - 1 (convex and decreasing in tau) from tau0 stay below the
        # threshold and converge fast, and need no support sizes but after the last one: after
        # two, ~97% of unit-normal rows of 31 already sit on their final support (short rows
        # have small supports, mostly done by the first closed form, and take none).
        n_newton = _ENTMAX_NEWTON if r0.shape[1] >= _SOFTMAX_LONG_ROWS else 0
        for i in range(n_newton):
            d = torch.where(done, d, d + (s2 - s2.sqrt()) / s1)
            torch.sub(r0, d, out=r).clamp_min_(0.0)
            if i + 1 < n_newton:
                s1 = r.sum(-1, keepdim=True)
                s2 = torch.linalg.vector_norm(r, dim=-1, keepdim=True).square_()
            else:
                c, s1, s2 = _entmax_stats(r, s, ones)
            evals += ~done
    else:
        d, c, s1, s2, evals = state
        torch.sub(r0, d, out=r).clamp_min_(0.0)
        done = torch.zeros_like(c, dtype=torch.bool)
    first = state is not None  # resumed rows take at least one step before regathering
    while True:
        active = ~done & (evals < _ENTMAX_MAX_EVALS)
        n_active = int(active.sum())
        if n_active == 0 or (2 * n_active <= n and not first):
            break
        first = False
        nxt, closed, lower = _entmax_next(d, c, s1, s2)
        d = torch.where(active, nxt, d)  # finished rows stay where they are, bit for bit
        torch.sub(r0, d, out=r).clamp_min_(0.0)
        c_new, s1, s2 = _entmax_stats(r, s, ones)
        done = done | (active & closed & ((c_new == c) | ((c <= 2) & lower)))
        c = c_new
        evals = evals + active.to(evals.dtype)
    open_ = ~done
    if not bool(open_.any()):
        return None
    idx = open_.view(-1).nonzero().view(-1)
    return idx, tuple(t.index_select(0, idx) for t in (d, c, s1, s2, evals))


class _Entmax15Fn(_SimplexFn):
    """1.5-entmax; ``J = diag(r) - r r^T / sum(r)`` with ``r = sqrt(p)``."""

    @staticmethod
    def _forward(z, gamma, dim, name):
        return _entmax15_forward(z, dim, name)

    @staticmethod
    def _jvp(pc, v, gamma, dim):
        # sqrt(p) with a zero derivative where p = 0 (sqrt's own is infinite there, and a
        # double backward would multiply it by 0).
        live = pc > 0
        return _entmax_jvp(torch.where(live, pc, 1.0).sqrt() * live, v, dim)

    @staticmethod
    def _vjp_aux(pc, g, gamma, dim, aux):
        if len(aux) == 1:  # short rows: r = sqrt(p) from the forward
            return _entmax_jvp(aux[0], g, dim)
        # Long rows: q = r / sum(r) and sum(r), and J g = sum(r) * q (g - sum(q g)), the
        # softmax backward at q (one fused kernel) times sum(r).
        q, rsum = aux
        return torch._softmax_backward_data(g, q, -1, q.dtype).mul_(rsum)


def _entmax_jvp(r: torch.Tensor, v: torch.Tensor, dim: int) -> torch.Tensor:
    rv = r * v
    # rsum >= 1 on any non-empty row (sum r >= sqrt(sum r^2) = 1); the clamp only keeps
    # all-masked rows at 0 / 1.
    rsum = _rowsum(r, dim).clamp_min_(1.0)
    return rv - r * (_rowsum(rv, dim) / rsum)


def entmax15(z: torch.Tensor, dim: int = -1, mask: Optional[torch.Tensor] = None) -> torch.Tensor:
    """1.5-entmax (Peters, Niculae & Martins, 2019), exact (sort-free on rows of 6 or more).

    ``p_i = [(alpha - 1) z_i - tau]_+ ** (1 / (alpha - 1))`` with ``alpha = 1.5``, i.e.
    ``p_i = max(z_i / 2 - tau, 0) ** 2`` with ``tau`` such that ``sum(p) = 1``.  Between softmax
    (alpha = 1) and sparsemax (alpha = 2): sparse, but smoother than sparsemax.

    Args:
        z: Scores, any floating dtype and shape (at least one dimension).
        dim: Dimension to normalize over.
        mask: Optional bool tensor broadcastable to ``z``; False entries get exactly 0.

    Returns:
        A tensor like ``z`` whose rows along ``dim`` lie on the simplex (zeros if fully masked).

    Raises:
        ValueError: ``z`` has NaN or +inf in an unmasked entry, or ``mask`` does not broadcast.

    Example:
        >>> import torch
        >>> entmax15(torch.tensor([2.0, 0.0, -4.0]))
        tensor([1., 0., 0.])
        >>> p = entmax15(torch.tensor([0.5, 0.0, -4.0]))
        >>> p
        tensor([0.6740, 0.3260, 0.0000])
        >>> float(p.sum())
        1.0
    """
    return _prepare_and_apply(_Entmax15Fn, z, None, dim, mask, "entmax15")


# --------------------------------------------------------------------------------------------
# softmax


def _softmax_forward(z: torch.Tensor, dim: int, name: str) -> torch.Tensor:
    if z.shape[dim] >= _SOFTMAX_LONG_ROWS:
        return _softmax_long(z, dim, name)
    # torch.softmax over a short last dimension (the critic's K = N - 1 or N) runs a per-row
    # kernel that is several times slower on CPU than these elementwise passes plus a row
    # sum.  _row_max also validates the scores and maps an all -inf row's maximum to a finite
    # value, so that row exponentiates to zeros instead of NaN.
    m = _row_max(z, dim, name)
    e = torch.sub(z, m).exp_()
    # Not _rowsum: torch.mv's rounding depends on how many rows share the call, and a row's
    # probabilities must not depend on the rest of the batch (vmap must equal a loop bit for
    # bit).  A plain reduction is row-local and costs a fraction of an elementwise pass here.
    # Every live row holds exp(0) = 1 at its maximum, so its sum is >= 1 and the clamp only
    # turns the 0 / 0 of an all-masked row into 0 / 1.
    return e.div_(e.sum(dim, keepdim=True).clamp_min_(1.0))


def _softmax_long(z: torch.Tensor, dim: int, name: str) -> torch.Tensor:
    """Softmax for long rows: ``torch.softmax`` itself, whose fused per-row kernel wins there.

    It is row-local, gives exact zeros for ``-inf`` scores, and a whole row of NaN exactly
    when the row holds a NaN or ``+inf`` or nothing attendable (its maximum then makes every
    ``z - max`` NaN), so one sum over the output finds all three; only then are the row
    maxima computed, to raise for bad scores or to zero the all-masked rows.
    """
    p = torch.softmax(z, dim)
    if _capturing() or not math.isfinite(float(p.sum())):
        m = _row_max(z, dim, name)  # raises for NaN or +inf (outside a CUDA graph capture)
        p.masked_fill_(m <= torch.finfo(m.dtype).min, 0.0)  # the rows of -inf
    return p


class _SoftmaxFn(_SimplexFn):
    """Softmax; ``J = diag(p) - p p^T``."""

    @staticmethod
    def _forward(z, gamma, dim, name):
        return _softmax_forward(z, dim, name)

    @staticmethod
    def _jvp(pc, v, gamma, dim):
        pv = pc * v
        return pv - pc * _rowsum(pv, dim)

    @staticmethod
    def _vjp_inplace(pc, g, gamma, dim):
        # p * (g - sum(p g)): masked and all-masked entries have p = 0, so their gradient is 0.
        # torch._softmax_backward_data has the same short-row slowness as the forward, and is
        # the fused kernel that wins on long rows.
        if pc.shape[dim] >= _SOFTMAX_LONG_ROWS:
            return torch._softmax_backward_data(g, pc, dim, pc.dtype)
        dot = _rowsum(pc * g, dim)
        return torch.sub(g, dot).mul_(pc)


def masked_softmax(
    z: torch.Tensor, dim: int = -1, mask: Optional[torch.Tensor] = None
) -> torch.Tensor:
    """Softmax along ``dim`` that honours a mask and returns zeros for fully masked rows.

    Plain ``torch.softmax`` gives NaN for a row of ``-inf``; this one gives zeros with a zero
    gradient, and rejects NaN or +inf scores like the sparse normalizers do.

    Args:
        z: Scores, any floating dtype and shape (at least one dimension).
        dim: Dimension to normalize over.
        mask: Optional bool tensor broadcastable to ``z``; False entries get exactly 0.

    Returns:
        A tensor like ``z`` whose rows along ``dim`` lie on the simplex (zeros if fully masked).

    Raises:
        ValueError: ``z`` has NaN or +inf in an unmasked entry, or ``mask`` does not broadcast.

    Example:
        >>> import torch
        >>> masked_softmax(torch.tensor([0.0, 0.0, 5.0]), mask=torch.tensor([True, True, False]))
        tensor([0.5000, 0.5000, 0.0000])
        >>> masked_softmax(torch.zeros(2), mask=torch.zeros(2, dtype=torch.bool))
        tensor([0., 0.])
    """
    return _prepare_and_apply(_SoftmaxFn, z, None, dim, mask, "masked_softmax")


# --------------------------------------------------------------------------------------------
# the normalizer registry (config names)


@dataclass(frozen=True)
class NormalizerSpec:
    """A registered normalizer: what a config name stands for and which options it takes.

    Attributes:
        name: The config name (lower case), e.g. ``"sparsemax"``.
        fn: The normalizer, called as ``fn(z, dim=dim, mask=mask, **params)``.
        params: The keyword arguments it takes, each mapped to its default value (read-only),
            e.g. ``{"gamma": 1.0}`` for ``"sparsemax"`` and ``{}`` for ``"softmax"``.
        check: ``None``, or a function that takes the full params dict (defaults filled in)
            and returns it validated and normalized; it raises :class:`ValueError` naming the
            bad parameter, its value and what was expected.
        description: One line for listings.
        capturable: It runs inside a CUDA graph capture (no host syncs, a fixed amount of work
            per call), so the update can be captured (``cuda_graph=True``).

    Example:
        >>> spec = normalizer_spec("sparsemax")
        >>> spec.name, spec.fn.__name__, dict(spec.params)
        ('sparsemax', 'gamma_sparsemax', {'gamma': 1.0})
        >>> spec.check({"gamma": 2})
        {'gamma': 2.0}
        >>> dict(normalizer_spec("softmax").params)
        {}
    """

    name: str
    fn: Callable[..., torch.Tensor]
    params: Mapping[str, Any] = field(default_factory=dict)
    check: Optional[Callable[[dict], dict]] = None
    description: str = ""
    capturable: bool = False

    def __post_init__(self):
        object.__setattr__(self, "params", MappingProxyType(dict(self.params)))


_REGISTRY: dict[str, NormalizerSpec] = {}

# Keyword names a normalizer's params may not use: ``fn`` is called as fn(z, dim=, mask=).
_RESERVED = ("z", "dim", "mask")


def _valid_names() -> str:
    return ", ".join(repr(n) for n in _REGISTRY)


def _key(name: Any) -> str:
    if not isinstance(name, str):
        raise ValueError(
            f"normalizer name must be a string; valid names: {_valid_names()}; got {name!r}"
        )
    return name.strip().lower()


def _run_check(spec: NormalizerSpec, params: dict) -> dict:
    if spec.check is None:
        return params
    checked = spec.check(dict(params))
    if not isinstance(checked, Mapping):
        raise TypeError(
            f"the check of normalizer {spec.name!r} must return the params dict, got "
            f"{type(checked).__name__}"
        )
    return dict(checked)


def register_normalizer(
    name: str,
    fn: Callable[..., torch.Tensor],
    *,
    params: Optional[Mapping[str, Any]] = None,
    check: Optional[Callable[[dict], dict]] = None,
    description: str = "",
    overwrite: bool = False,
    capturable: bool = False,
) -> NormalizerSpec:
    """Register ``fn`` under a config name, for :func:`make_normalizer` and the configs.

    ``fn(z, dim=-1, mask=None, **params)`` must map the scores ``z`` along ``dim`` onto the
    simplex and follow the module's conventions: ``mask`` (bool, broadcastable, True = may be
    attended) and ``-inf`` scores give exactly 0 with a zero gradient, a fully masked row gives
    zeros, and the result has the shape and dtype of ``z``.

    Args:
        name: Config name; stripped and lower-cased.
        fn: The normalizer.  It must accept ``dim``, ``mask`` and every key of ``params`` as
            keyword arguments.
        params: Keyword arguments ``fn`` takes from the config, each with its default value
            (e.g. ``{"gamma": 1.0}``); none by default.  ``z``, ``dim`` and ``mask`` are taken.
        check: Optional validator: takes the params dict (defaults filled in) and returns it,
            normalized; raises :class:`ValueError` naming the bad parameter, its value and what
            was expected.  The defaults must pass it (checked here).
        description: One line for listings.
        overwrite: Replace an existing registration of ``name`` (keeping its place in
            :func:`normalizer_names`) instead of raising.
        capturable: See :class:`NormalizerSpec`; defaults to ``False``.

    Returns:
        The stored :class:`NormalizerSpec`.

    Raises:
        ValueError: ``name`` is empty or already registered (without ``overwrite``), a
            ``params`` key is reserved or not an identifier, or the defaults fail ``check``.
        TypeError: ``fn`` or ``check`` is not callable, or ``fn`` does not take the keywords.

    Example:
        >>> import torch
        >>> def tempered_softmax(z, dim=-1, mask=None, temperature=1.0):
        ...     return masked_softmax(z / temperature, dim=dim, mask=mask)
        >>> spec = register_normalizer("tempered", tempered_softmax, params={"temperature": 1.0})
        >>> "tempered" in normalizer_names()
        True
        >>> f = make_normalizer("tempered", temperature=2.0)
        >>> f
        make_normalizer('tempered', temperature=2.0)
        >>> f(torch.tensor([2.0, 0.0]))
        tensor([0.7311, 0.2689])
        >>> _ = unregister_normalizer("tempered")
    """
    key = _key(name)
    if not key:
        raise ValueError(f"register_normalizer: name must not be empty, got {name!r}")
    if not callable(fn):
        raise TypeError(f"register_normalizer({key!r}): fn must be callable, got {fn!r}")
    if check is not None and not callable(check):
        raise TypeError(f"register_normalizer({key!r}): check must be callable, got {check!r}")
    params = dict(params or {})
    for param in params:
        if not isinstance(param, str) or not param.isidentifier() or param in _RESERVED:
            raise ValueError(
                f"register_normalizer({key!r}): parameter name {param!r} must be an identifier "
                f"other than {', '.join(_RESERVED)}"
            )
    try:
        signature = inspect.signature(fn)
    except (TypeError, ValueError):  # some builtins have none; they are called as they are
        signature = None
    if signature is not None:
        try:
            signature.bind(None, dim=-1, mask=None, **params)
        except TypeError as err:
            takes = ", ".join(["dim", "mask", *params])
            raise TypeError(
                f"register_normalizer({key!r}): fn must take (z, {takes}) as keyword "
                f"arguments: {err}"
            ) from None
    if key in _REGISTRY and not overwrite:
        raise ValueError(
            f"normalizer {key!r} is already registered (pass overwrite=True to replace it)"
        )
    spec = NormalizerSpec(key, fn, params, check, description, bool(capturable))
    _run_check(spec, params)  # the defaults must be valid
    _REGISTRY[key] = spec
    return spec


def unregister_normalizer(name: str) -> NormalizerSpec:
    """Remove a registered normalizer (for tests and plugins); returns its spec.

    Args:
        name: A registered name (case-insensitive).

    Returns:
        The removed :class:`NormalizerSpec`; ``register_normalizer(**vars(spec))`` would put it
        back (at the end of :func:`normalizer_names`).

    Raises:
        ValueError: ``name`` is not registered (the message lists the valid names).

    Example:
        >>> spec = register_normalizer("plain", masked_softmax)
        >>> unregister_normalizer("Plain") is spec
        True
        >>> "plain" in normalizer_names()
        False
    """
    return _REGISTRY.pop(normalizer_spec(name).name)


def normalizer_spec(name: str) -> NormalizerSpec:
    """The :class:`NormalizerSpec` registered under ``name``.

    Args:
        name: A registered name (case-insensitive, surrounding spaces ignored).

    Returns:
        Its spec; ``normalizer_spec(name).params`` tells which keyword arguments (e.g.
        ``gamma``) the normalizer takes.

    Raises:
        ValueError: ``name`` is not a string or not registered (the message lists the valid
            names).

    Example:
        >>> normalizer_spec(" SparseMax ").name
        'sparsemax'
        >>> "gamma" in normalizer_spec("entmax15").params
        False
    """
    key = _key(name)
    if key not in _REGISTRY:
        raise ValueError(f"unknown normalizer {name!r}; valid names: {_valid_names()}")
    return _REGISTRY[key]


def normalizer_names() -> tuple[str, ...]:
    """The registered normalizer names, in registration order (the built-ins first).

    Returns:
        A tuple of names, e.g. ``('softmax', 'sparsemax', 'entmax15')``.

    Example:
        >>> normalizer_names()[:3]
        ('softmax', 'sparsemax', 'entmax15')
    """
    return tuple(_REGISTRY)


class _Normalizer:
    """A named normalizer ``(z, dim=-1, mask=None) -> p`` as returned by :func:`make_normalizer`."""

    def __init__(self, name: str, fn: Callable, params: Optional[Mapping[str, Any]] = None):
        self.name = name
        self.params = dict(params or {})
        self._fn = fn

    @property
    def gamma(self) -> Optional[GammaLike]:
        """The ``gamma`` parameter, or ``None`` for a normalizer without one."""
        return self.params.get("gamma")

    def __call__(
        self, z: torch.Tensor, dim: int = -1, mask: Optional[torch.Tensor] = None, **params
    ) -> torch.Tensor:
        """Normalize ``z``; ``params`` override the bound ones for this call (e.g. a ``gamma``
        that changes over training), and must be parameters the normalizer declares."""
        if params:
            unknown = sorted(set(params) - set(self.params))
            if unknown:
                raise TypeError(
                    f"normalizer {self.name!r} takes no parameter(s) {unknown}; "
                    f"it takes {sorted(self.params)}"
                )
            return self._fn(z, dim=dim, mask=mask, **{**self.params, **params})
        return self._fn(z, dim=dim, mask=mask, **self.params)

    def __repr__(self) -> str:
        args = [repr(self.name)]
        for key, value in self.params.items():
            shown = "<tensor>" if isinstance(value, torch.Tensor) else repr(value)
            args.append(f"{key}={shown}")
        return f"make_normalizer({', '.join(args)})"


def make_normalizer(name: str, **kwargs) -> Callable[..., torch.Tensor]:
    """Build a normalizer ``f(z, dim=-1, mask=None)`` from a registered config name.

    Args:
        name: A name from :func:`normalizer_names`, case-insensitive: built in are
            ``"softmax"`` (MAAC), ``"sparsemax"`` (SparseMAAC; takes ``gamma``, default 1.0)
            and ``"entmax15"``.
        **kwargs: The normalizer's parameters (``normalizer_spec(name).params``, which also
            gives the defaults for those left out), e.g. ``gamma`` for ``"sparsemax"``: a
            positive finite float or a tensor (see :func:`gamma_sparsemax`).

    Returns:
        A callable ``f(z, dim=-1, mask=None) -> torch.Tensor``, with attributes ``name``,
        ``params`` (the checked parameters, defaults included) and ``gamma`` (``None`` for a
        normalizer without one).

    Raises:
        ValueError: Unknown ``name`` (the message lists the valid names) or a parameter
            rejected by the normalizer's check (e.g. ``gamma`` not finite or not > 0).
        TypeError: A keyword argument the chosen normalizer does not take, or a parameter of
            the wrong type.

    Example:
        >>> import torch
        >>> f = make_normalizer("sparsemax", gamma=0.5)
        >>> f
        make_normalizer('sparsemax', gamma=0.5)
        >>> f(torch.tensor([1.0, 0.8, -1.0]))
        tensor([0.7000, 0.3000, 0.0000])
        >>> make_normalizer("softmax")(torch.zeros(4))
        tensor([0.2500, 0.2500, 0.2500, 0.2500])
        >>> make_normalizer("sparsemax").params, make_normalizer("entmax15").gamma is None
        ({'gamma': 1.0}, True)
    """
    spec = normalizer_spec(name)
    unknown = sorted(set(kwargs) - set(spec.params))
    if unknown:
        takes = ", ".join(spec.params) if spec.params else "no keyword arguments"
        raise TypeError(
            f"normalizer {spec.name!r} got unexpected keyword argument(s) {', '.join(unknown)}; "
            f"it takes {takes}"
        )
    params = _run_check(spec, {**spec.params, **kwargs})
    return _Normalizer(spec.name, spec.fn, params)


def _check_sparsemax_params(params: dict) -> dict:
    gamma = params["gamma"]
    if not isinstance(gamma, torch.Tensor):
        # A tensor gamma is checked where it is used (its values may change, e.g. learnable).
        gamma = _check_gamma_float(gamma, "normalizer 'sparsemax'")
    return {**params, "gamma": gamma}


register_normalizer(
    "softmax", masked_softmax, description="MAAC: dense softmax attention", capturable=True
)
register_normalizer(
    "sparsemax",
    gamma_sparsemax,
    params={"gamma": 1.0},
    check=_check_sparsemax_params,
    description="SparseMAAC: γ-sparsemax, sparsemax(z / gamma); smaller gamma is sparser",
)
register_normalizer("entmax15", entmax15, description="1.5-entmax (Peters et al., 2019)")
