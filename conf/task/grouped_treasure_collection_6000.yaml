# @package _global_
# Grouped CTC at 3x the reproduction's budget (6,000 episodes, issue #24: does either arm come
# to attend to its team given more?), evaluated and snapshotted every 100 episodes.
defaults:
  - override /env: grouped_treasure_collection

task: grouped_treasure_collection_6000
env:
  backend: vectorized
experiment:
  episodes: 6000
  eval_every_episodes: 100
  eval_episodes: 48
  attention_every_episodes: 100
