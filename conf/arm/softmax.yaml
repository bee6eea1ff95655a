# @package _global_
# MAAC: softmax attention (the baseline of every comparison).
arm: softmax
attn:
  normalizer: softmax
