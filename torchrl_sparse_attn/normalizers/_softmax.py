"""Softmax with the normalizers' conventions: masks, checks, all-masked rows give zeros."""

from __future__ import annotations

import math
from typing import Optional

import torch

from ._common import (
    _SOFTMAX_LONG_ROWS,
    _capturing,
    _prepare_and_apply,
    _row_max,
    _rowsum,
)
from ._function import _SimplexFn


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
