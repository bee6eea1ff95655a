# @package _global_
# 1.5-entmax attention.
arm: entmax15
attn:
  normalizer: entmax15
