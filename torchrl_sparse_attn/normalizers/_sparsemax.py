"""γ-sparsemax: ``sparsemax(z / gamma)`` by Michelot's support-shrinking iteration, no sort."""

from __future__ import annotations

from typing import Optional

import torch

from ._common import (
    _CHUNK,
    _IN_PLACE,
    _SPARSEMAX_LONG_ROWS,
    GammaLike,
    _checked_max,
    _count,
    _fold_max,
    _keep_aux,
    _prepare_and_apply,
    _row_chunks,
    _row_max,
    _rowsum,
    _scaled,
)
from ._function import _SimplexFn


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
