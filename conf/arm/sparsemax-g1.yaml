# @package _global_
# SparseMAAC: gamma-sparsemax attention, gamma = 1.
arm: sparsemax-g1
attn:
  normalizer: sparsemax
  gamma: 1
