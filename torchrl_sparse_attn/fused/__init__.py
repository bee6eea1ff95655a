"""The critic's attention chain fused: logits → scale, masks, normalizer, regularizer, in one
call forward and backward, on a C++, ``torch.compile`` or Triton route (:mod:`.chain`)."""

from .chain import (
    FUSED_OPTIONS,
    NORMALIZERS,
    ROUTES,
    attention_chain,
    normalize_rows,
    resolve_route,
)

__all__ = [
    "FUSED_OPTIONS",
    "NORMALIZERS",
    "ROUTES",
    "attention_chain",
    "normalize_rows",
    "resolve_route",
]
