# Cooperative Treasure Collection (MAAC): 6 collectors carry treasures to 2 deposits.
defaults:
  - env_schema
  - _self_

# make_torchrl_env name.
name: treasure_collection
# pettingzoo (ParallelEnv through PettingZooWrapper, as MAAC) or vectorized (native batched env, faster).
backend: pettingzoo
# Parallel worlds used for collection (MAAC: 12).
num_envs: 12
# Steps per episode (MAAC: 100).
episode_length: 100
# The paper reports the return averaged over collectors.
report_group: collector
# Extra scenario options (e.g. n_collectors, n_deposits, n_treasures).
options: {}
