# @package _global_
# SparseMAAC: gamma-sparsemax attention, gamma = 0.1.
arm: sparsemax-g0.1
attn:
  normalizer: sparsemax
  gamma: 0.1
