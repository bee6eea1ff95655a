"""Today's path of the attention chain, op by op: the normalizers of :mod:`..normalizers` and
MAAC's regularizer in plain torch (what the critic ran before the fused routes, and runs where
they do not apply)."""

from __future__ import annotations

import math

import torch

from ..normalizers import entmax15, gamma_sparsemax, masked_softmax

NORMALIZERS = {"softmax": masked_softmax, "sparsemax": gamma_sparsemax, "entmax15": entmax15}


def allowed_mask(present: torch.Tensor | None, m: int, h: int, n: int, device) -> torch.Tensor:
    """``[M, H, N, N]`` boolean (an expanded view): whom each agent may attend."""
    allowed = ~torch.eye(n, dtype=torch.bool, device=device)
    if present is not None:
        allowed = allowed & present[:, None, None, :]
    else:
        allowed = allowed.expand(1, 1, n, n)
    return allowed.expand(m, h, n, n)


def regularizer_rows(logits: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor:
    """``[M, H, N]``: per row, the mean squared unscaled logit over the allowed keys."""
    logits_f = logits if logits.dtype == torch.float64 else logits.float()
    allowed_f = allowed.to(logits_f.dtype)
    n_valid = allowed_f.sum(-1).clamp_min(1.0)
    return (logits_f.square() * allowed_f).sum(-1) / n_valid


def chain(
    logits: torch.Tensor,
    present: torch.Tensor | None,
    normalizer: str,
    gamma,
    head_dim: int,
    want_reg: bool = True,
):
    """``(weights [M, H, N, N], reg rows [M, H, N] or None)`` as the unfused critic computes
    them: ``normalizer(logits / sqrt(head_dim))`` with the self mask and absent agents masked,
    and the regularizer of the unscaled logits."""
    m, h, n, _ = logits.shape
    allowed = allowed_mask(present, m, h, n, logits.device)
    kwargs = {}
    if normalizer == "sparsemax":
        kwargs["gamma"] = gamma[:, None, None] if isinstance(gamma, torch.Tensor) else gamma
    weights = NORMALIZERS[normalizer](logits / math.sqrt(head_dim), dim=-1, mask=allowed, **kwargs)
    reg = regularizer_rows(logits, allowed) if want_reg else None
    return weights, reg
