# @package _global_
# gamma-sparsemax with one gamma per head learned through the critic loss, from gamma = 1.
arm: sparsemax-learned
attn:
  normalizer: sparsemax
  gamma: 1.0
  learn_gamma: true
