"""The critic's attention chain fused: logits → scale, masks, normalizer, regularizer, in one
call forward and backward, on a C++, ``torch.compile`` or Triton route (:mod:`.chain`); and the
attention's products on agent-major tensors at small agent counts (:mod:`.products`)."""

from . import products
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
    "products",
    "resolve_route",
]
