# @package _global_
# MPE2 simple_spread (N = 3), batches of 256 every 25 transitions, 1,008 episodes (a run under
# 10 minutes), evaluated (48 episodes) and snapshotted every 252.
defaults:
  - override /env: simple_spread

task: simple_spread
algo:
  batch_size: 256
  steps_per_update: 25
experiment:
  episodes: 1008
  eval_every_episodes: 252
  eval_episodes: 48
  attention_every_episodes: 252
