"""The ``torch.compile`` route: the chain as two plain torch functions (forward; backward with
the same closed-form vector-Jacobian products as the reference normalizers), each compiled by
inductor, whose CPU code generation fuses the elementwise passes into loops.

The forward finds the sparse normalizers' thresholds by sorting (what a compiled graph can
hold: no data-dependent loop); the results are the same closed forms on the same supports as
the reference's sort-free searches.  Compiled graphs are cached by inductor
(``$TORCHINDUCTOR_CACHE_DIR``), so a second process with the same shapes loads them instead of
compiling (``python -m benchmarks.attention_chain --compile-times`` measures both).
"""

from __future__ import annotations

import functools
import math

import torch

KINDS = {"softmax": 0, "sparsemax": 1, "entmax15": 2}


def _allowed(present: torch.Tensor | None, n: int, device) -> torch.Tensor:
    eye = torch.eye(n, dtype=torch.bool, device=device)
    if present is None:
        return (~eye)[None, None]
    return (~eye)[None, None] & present[:, None, None, :]


def forward_math(logits, present, gamma, sqrt_d: float, kind: int):
    """``(weights, reg rows, bad)``: the chain's forward in plain torch ops (``bad``: 1 for NaN,
    2 for +inf among the allowed scores, summed over the batch as flags)."""
    n = logits.shape[-1]
    allowed = _allowed(present, n, logits.device)
    x = torch.where(allowed, logits / sqrt_d, float("-inf"))
    bad = (
        torch.isnan(x).any().to(torch.int64) + 2 * torch.isposinf(x).any().to(torch.int64)
    ).reshape(1)
    lowest = torch.finfo(x.dtype).min
    mx = x.amax(-1, keepdim=True).clamp_min(lowest)
    alive = mx > lowest
    if kind == 0:
        e = torch.exp(x - mx)
        p = e / e.sum(-1, keepdim=True).clamp_min(1.0)
    elif kind == 1:
        # u's top entry is 0 and the threshold lies in [-1, 0): masked entries at -2 never
        # enter the support (and keep the prefix sums finite).
        u = torch.where(allowed, (x - mx) / gamma.view(1, -1, 1, 1), -2.0)
        us = torch.sort(u, dim=-1, descending=True).values
        ks = torch.arange(1, n + 1, dtype=u.dtype, device=u.device)
        cs = us.cumsum(-1)
        support = (1.0 + ks * us > cs).sum(-1, keepdim=True).clamp_min(1)
        tau = (cs.gather(-1, support - 1) - 1.0) / support.to(u.dtype)
        p = torch.where(alive, (u - tau).clamp_min(0.0), 0.0)
    else:
        xh = torch.where(allowed, ((x - mx) * 0.5).clamp_min(-2.0), -2.0)
        xs = torch.sort(xh, dim=-1, descending=True).values
        ks = torch.arange(1, n + 1, dtype=xh.dtype, device=xh.device)
        csum = xs.cumsum(-1)
        mean = csum / ks
        ss = (xs * xs).cumsum(-1) - csum * mean
        delta = ((1.0 - ss) / ks).clamp_min(0.0)
        tau_k = mean - delta.sqrt()
        support = (tau_k <= xs).sum(-1, keepdim=True).clamp_min(1)
        tau = tau_k.gather(-1, support - 1)
        r = torch.where(alive, (xh - tau).clamp_min(0.0), 0.0)
        p = r * r
    allowed_f = allowed.to(logits.dtype)
    n_valid = allowed_f.sum(-1).clamp_min(1.0)
    reg = torch.where(allowed, logits * logits, 0.0).sum(-1) / n_valid
    return p, reg, bad


def backward_math(logits, p, g, greg, present, gamma, sqrt_d: float, kind: int, need_gamma: bool):
    """``(grad logits, grad gamma per head or None)`` from the saved ``logits`` and ``p``."""
    n = logits.shape[-1]
    dgamma = None
    if kind == 0:
        dzs = p * (g - (p * g).sum(-1, keepdim=True))
    elif kind == 1:
        s = p > 0
        cnt = s.sum(-1, keepdim=True).clamp_min(1).to(p.dtype)
        gbar = torch.where(s, g, 0.0).sum(-1, keepdim=True) / cnt
        gam = gamma.view(1, -1, 1, 1)
        dzs = torch.where(s, g - gbar, 0.0) / gam
        if need_gamma:
            rows = -((g * p).sum(-1, keepdim=True) - gbar) / gam
            dgamma = rows.sum((0, 2, 3))
    else:
        r = torch.sqrt(p)
        rsum = r.sum(-1, keepdim=True).clamp_min(1.0)
        rg = (r * g).sum(-1, keepdim=True)
        dzs = r * g - r * (rg / rsum)
    dz = dzs / sqrt_d
    if greg is not None:
        allowed = _allowed(present, n, logits.device)
        n_valid = allowed.to(logits.dtype).sum(-1, keepdim=True).clamp_min(1.0)
        dz = dz + torch.where(allowed, (2.0 * greg.unsqueeze(-1) / n_valid) * logits, 0.0)
    return dz, dgamma


# One graph per shape, dtype, normalizer and flags: more than dynamo's default of 8 per function.
RECOMPILE_LIMIT = 512


@functools.lru_cache(maxsize=None)
def _compiled(which: str):
    fn = forward_math if which == "forward" else backward_math
    return torch.compile(fn, dynamic=False, fullgraph=True)


def run(which: str, *args):
    """Call the compiled ``"forward"`` or ``"backward"`` (compiling it for new arguments)."""
    with torch._dynamo.config.patch(recompile_limit=RECOMPILE_LIMIT):
        return _compiled(which)(*args)


def scale_of(head_dim: int) -> float:
    return math.sqrt(head_dim)
