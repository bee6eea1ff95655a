# Rover-Tower (MAAC): 4 rovers guided to goals by 4 towers that see them.
defaults:
  - env_schema
  - _self_

# make_torchrl_env name.
name: rover_tower
# pettingzoo (ParallelEnv through PettingZooWrapper, as MAAC) or vectorized (native batched env, faster).
backend: pettingzoo
# Parallel worlds used for collection (MAAC: 12).
num_envs: 12
# Steps per episode (MAAC: 25).
episode_length: 25
# The paper reports the return averaged over rovers (a rover and its tower share their reward).
report_group: rover
# Extra scenario options.
options: {}
