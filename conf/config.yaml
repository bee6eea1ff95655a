# Root of the composition: `python train.py env=rover_tower attn=sparsemax attn.gamma=0.01`.
# Typed by TrainConfig (torchrl_sparse_attn/config.py): unknown keys and wrong types fail at compose time.
defaults:
  - train_schema
  - _self_
  - env: rover_tower
  - attn: softmax
  - algo: maac
  - experiment: paper
  - override hydra/job_logging: default

# Run seed: torch and numpy get it, world k of the collection env gets seed + 1000 k (MAAC's scheme).
seed: 0
# Learner device (networks, losses, replay storage): cpu, cuda, cuda:N. Environments stay on the CPU.
device: cpu
# Torch threads of this job; 0 = all cores for a single job, cores / n_jobs under the joblib launcher.
num_threads: 0
# Run directory of an earlier run to continue from its last checkpoint.
resume: null
# TorchRL loggers besides metrics.csv: any of csv, tensorboard, wandb.
loggers: [csv]
# Progress bar on stderr.
progress: true
# Modules imported first, e.g. one registering a normalizer or a logger: plugins=[mypkg.norms].
plugins: []

hydra:
  run:
    dir: outputs/${hydra:runtime.choices.env}/${hydra:runtime.choices.attn}-g${attn.gamma}/seed${seed}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${hydra:runtime.choices.env}_${hydra:runtime.choices.attn}-g${attn.gamma}_seed${seed}
  job:
    chdir: false
