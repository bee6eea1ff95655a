# @package _global_
# The paper's full budget and evaluation cadence (50,000 episodes): the schema's defaults,
# ExperimentConfig in torchrl_sparse_attn/training/config.py, with their comments there.
experiment: {}
