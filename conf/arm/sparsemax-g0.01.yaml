# @package _global_
# SparseMAAC: gamma-sparsemax attention, gamma = 0.01.
arm: sparsemax-g0.01
attn:
  normalizer: sparsemax
  gamma: 0.01
