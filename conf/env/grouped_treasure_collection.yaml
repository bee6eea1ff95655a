# Grouped Cooperative Treasure Collection (SparseMAAC): two independent CTC teams share one arena.
defaults:
  - env_schema
  - _self_

# make_torchrl_env name.
name: grouped_treasure_collection
# pettingzoo (ParallelEnv through PettingZooWrapper) or vectorized (native batched env, faster).
backend: pettingzoo
# Parallel worlds used for collection (MAAC: 12).
num_envs: 12
# Steps per episode.
episode_length: 100
# The paper reports the return averaged over collectors.
report_group: collector
# Extra scenario options (e.g. n_teams).
options: {}
