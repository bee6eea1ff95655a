# @package _global_
# VMAS balance (3 agents, 50 steps) with continuous actions (issue #28), 384 episodes,
# evaluated (48 episodes) and snapshotted every 96.
defaults:
  - override /env: vmas
  - override /algo: maac_continuous

task: vmas_balance_continuous
env:
  scenario: balance
  kwargs:
    n_agents: 3
  episode_length: 50
  continuous_actions: true
experiment:
  episodes: 384
  eval_every_episodes: 96
  eval_episodes: 48
  attention_every_episodes: 96
