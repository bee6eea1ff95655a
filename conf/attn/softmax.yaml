# MAAC: softmax attention weights.
defaults:
  - attn_schema
  - _self_

# Attention normalizer.
normalizer: softmax
# Unused by softmax (kept so sweeps over gamma compose for every normalizer).
gamma: 1.0
