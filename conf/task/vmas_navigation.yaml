# @package _global_
# VMAS navigation (3 agents, discrete actions, 50 steps), 384 episodes (a run under 10
# minutes), evaluated (48 episodes) and snapshotted every 96.
defaults:
  - override /env: vmas

task: vmas_navigation
env:
  scenario: navigation
  kwargs:
    n_agents: 3
  episode_length: 50
experiment:
  episodes: 384
  eval_every_episodes: 96
  eval_episodes: 48
  attention_every_episodes: 96
