"""The critic's attention chain fused: logits → scale, masks, normalizer, regularizer, in one
call forward and backward, on a C++, ``torch.compile`` or Triton route (:mod:`.chain`); and the
attention's products on agent-major tensors at small agent counts (:mod:`.products`), and the
whole attention a few samples at a time at large ones (:mod:`.blocked`)."""

from . import blocked, products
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
    "blocked",
    "normalize_rows",
    "products",
    "resolve_route",
]
