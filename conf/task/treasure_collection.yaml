# @package _global_
# Cooperative Treasure Collection, the reproduction's budget (1,008 episodes: the issue's 1,000
# rounded up to 12 worlds), evaluated (48 episodes) and snapshotted every 100 episodes.
defaults:
  - override /env: treasure_collection

task: treasure_collection
env:
  backend: vectorized
experiment:
  episodes: 1008
  eval_every_episodes: 100
  eval_episodes: 48
  attention_every_episodes: 100
