"""1.5-entmax by a sort-free search for ``tau`` (sorting kept for short rows and as a fallback)."""

from __future__ import annotations

from typing import Optional

import torch

from ._common import (
    _CHUNK,
    _ENTMAX_LONG_ROWS,
    _ENTMAX_MAX_EVALS,
    _ENTMAX_NEWTON,
    _SOFTMAX_LONG_ROWS,
    _checked_max,
    _fold_max,
    _keep_aux,
    _prepare_and_apply,
    _row_chunks,
    _row_max,
    _rowsum,
)
from ._function import _SimplexFn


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
