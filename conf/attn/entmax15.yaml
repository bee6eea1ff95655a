# 1.5-entmax attention weights (Peters et al., 2019): sparse, smoother than sparsemax.
defaults:
  - attn_schema
  - _self_

# Attention normalizer.
normalizer: entmax15
