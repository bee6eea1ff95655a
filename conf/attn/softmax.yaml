# MAAC: softmax attention weights.
defaults:
  - attn_schema
  - _self_

# Attention normalizer.
normalizer: softmax
