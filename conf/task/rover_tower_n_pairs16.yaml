# @package _global_
# Rover-Tower at 32 agents (16 pairs, issue #14), critic and policies shared over agents,
# 2,004 episodes, evaluated (48 episodes) and snapshotted every 300.
defaults:
  - override /env: rover_tower

task: rover_tower_n_pairs16
env:
  backend: vectorized
  options:
    n_pairs: 16
algo:
  share_critic_params: true
  share_policy_params: true
experiment:
  episodes: 2004
  eval_every_episodes: 300
  eval_episodes: 48
  attention_every_episodes: 300
