# MAAC's hyperparameters, as the reference code's final defaults (SparseMAAC keeps them all).
# The values and their comments live in one place, the schema's defaults: AlgoConfig in
# torchrl_sparse_attn/training/config.py (`python train.py --cfg job` prints them). Another algo preset
# lists only what it changes, e.g. conf/algo/shared.yaml with `share_critic_params: true`.
defaults:
  - algo_schema
  - _self_
