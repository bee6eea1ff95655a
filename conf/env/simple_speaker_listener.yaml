# MPE2 simple_speaker_listener: a speaker that sees the goal guides a listener that moves (MPE's usual max_cycles = 25).
defaults:
  - env_schema
  - _self_

name: pettingzoo
factory: mpe2.simple_speaker_listener_v4:parallel_env
kwargs:
  max_cycles: ${env.episode_length}
episode_length: 25
