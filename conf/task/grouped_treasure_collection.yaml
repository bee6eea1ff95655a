# @package _global_
# Grouped CTC (the SparseMAAC paper's), the reproduction's budget (2,004 episodes), evaluated
# (48 episodes) and snapshotted every 100 episodes.
defaults:
  - override /env: grouped_treasure_collection

task: grouped_treasure_collection
env:
  backend: vectorized
experiment:
  episodes: 2004
  eval_every_episodes: 100
  eval_episodes: 48
  attention_every_episodes: 100
