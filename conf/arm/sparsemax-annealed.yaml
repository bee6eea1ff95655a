# @package _global_
# gamma-sparsemax with gamma annealed exponentially from 1 to 0.01 over attn.gamma_anneal_episodes
# (the reproduction's runs: the first half of their budget).
arm: sparsemax-annealed
attn:
  normalizer: sparsemax
  gamma: 1.0
  gamma_schedule: exponential
  gamma_final: 0.01
