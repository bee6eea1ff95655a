# @package _global_
# SISL pursuit (8 pursuers, 7 x 7 x 3 observation grids flattened, discrete actions, 25 steps;
# issue #28), 480 episodes, evaluated (48 episodes) and snapshotted every 120.
defaults:
  - override /env: pettingzoo

task: pursuit
env:
  factory: pettingzoo.sisl.pursuit_v5:parallel_env
  kwargs:
    max_cycles: 25
  episode_length: 25
experiment:
  episodes: 480
  eval_every_episodes: 120
  eval_episodes: 48
  attention_every_episodes: 120
