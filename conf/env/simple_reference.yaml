# MPE2 simple_reference: two agents that know each other's goal communicate and move (MPE's usual max_cycles = 25).
defaults:
  - env_schema
  - _self_

name: pettingzoo
factory: mpe2.simple_reference_v3:parallel_env
kwargs:
  max_cycles: ${env.episode_length}
episode_length: 25
