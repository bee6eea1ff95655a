# SparseMAAC: gamma-sparsemax attention weights, sparsemax(z / gamma).
defaults:
  - attn_schema
  - _self_

# Attention normalizer. Its temperature is attn.gamma (default 1.0; smaller is sparser, one-hot
# once gamma <= the gap between the two largest scores): attn=sparsemax attn.gamma=0.1.
normalizer: sparsemax
