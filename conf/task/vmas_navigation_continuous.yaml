# @package _global_
# VMAS navigation (3 agents, 50 steps) with continuous actions (issue #28; tanh-Gaussian
# policies, a learned temperature), 384 episodes, evaluated (48 episodes) and snapshotted
# every 96.
defaults:
  - override /env: vmas
  - override /algo: maac_continuous

task: vmas_navigation_continuous
env:
  scenario: navigation
  kwargs:
    n_agents: 3
  episode_length: 50
  continuous_actions: true
experiment:
  episodes: 384
  eval_every_episodes: 96
  eval_episodes: 48
  attention_every_episodes: 96
