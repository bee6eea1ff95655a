# A VMAS scenario with discrete actions (9 for 2-D agents, diagonals included), all worlds
# stepped as one batch on env.device:
#   python train.py env=vmas env.scenario=navigation +env.kwargs.n_agents=3
# Every world's episode ends at env.episode_length; a world that terminates earlier (balance:
# the package falls) waits for the round's end without reward or stored transitions.
defaults:
  - env_schema
  - _self_

name: vmas
# The VMAS scenario: balance, navigation, sampling, transport, ... (required).
scenario: ???
# Steps per episode (VMAS's usual max_steps).
episode_length: 100
