# @package _global_
# Rover-Tower, the reproduction's budget (10,008 episodes), evaluated (48 episodes) and
# snapshotted every 500 episodes.
defaults:
  - override /env: rover_tower

task: rover_tower
env:
  backend: vectorized
experiment:
  episodes: 10008
  eval_every_episodes: 500
  eval_episodes: 48
  attention_every_episodes: 500
