# Root of the composition: `python train.py env=rover_tower attn=sparsemax attn.gamma=0.01`.
# Typed by TrainConfig (torchrl_sparse_attn/training/config.py): unknown keys and wrong types fail
# at compose time.
defaults:
  - train_schema
  - _self_
  - env: rover_tower
  - attn: softmax
  - algo: maac
  - experiment: paper
  - override hydra/job_logging: default

# The top-level keys (seed, device, num_threads, resume, loggers, progress, precision,
# cuda_graph, plugins) and their defaults are TrainConfig's fields, with their comments there;
# `python train.py --cfg job` prints the composed config.

hydra:
  run:
    dir: outputs/${hydra:runtime.choices.env}/${hydra:runtime.choices.attn}-g${attn.gamma}/seed${seed}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${hydra:runtime.choices.env}_${hydra:runtime.choices.attn}-g${attn.gamma}_seed${seed}
  job:
    chdir: false
