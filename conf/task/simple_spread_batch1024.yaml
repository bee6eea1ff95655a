# @package _global_
# MPE2 simple_spread (N = 3) with MAAC's batches of 1,024 every 100 transitions, 1,008 episodes
# (it did not leave the random policy's return within this budget: kept as evidence),
# evaluated (48 episodes) and snapshotted every 252.
defaults:
  - override /env: simple_spread

task: simple_spread_batch1024
experiment:
  episodes: 1008
  eval_every_episodes: 252
  eval_episodes: 48
  attention_every_episodes: 252
