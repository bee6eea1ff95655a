# Any PettingZoo ParallelEnv with discrete actions, by import path:
#   python train.py env=pettingzoo env.factory=mypkg.envs:make_env +env.kwargs.n=4 env.episode_length=50
# Worlds run in a SerialEnv of PettingZooWrapper, world k seeded seed + 1000 k (every later
# episode reseeded from it); agents are grouped by their name before a trailing _<int>.
defaults:
  - env_schema
  - _self_

name: pettingzoo
# Import path of a callable returning the env (module:callable or module.callable).
factory: ???
# Steps per episode: every world's episodes must end together there (e.g. the env's max_cycles).
episode_length: ???
