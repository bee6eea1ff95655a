# MPE2 simple_spread: cooperative navigation, N = 3 agents spread over 3 landmarks (MPE's usual max_cycles = 25).
defaults:
  - env_schema
  - _self_

name: pettingzoo
factory: mpe2.simple_spread_v3:parallel_env
kwargs:
  N: 3
  max_cycles: ${env.episode_length}
episode_length: 25
