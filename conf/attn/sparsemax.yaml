# SparseMAAC: gamma-sparsemax attention weights, sparsemax(z / gamma).
defaults:
  - attn_schema
  - _self_

# Attention normalizer.
normalizer: sparsemax
# Temperature: smaller is sparser (one-hot once gamma <= the gap between the two largest scores). Must be > 0.
gamma: 1.0
