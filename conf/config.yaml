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
  # an arm of a comparison (conf/arm/): arm=sparsemax-g0.1; none by default
  - arm: null
  # a task of a comparison (conf/task/): an env with its settings and budget; none by default
  - task: null
  - override hydra/job_logging: default

# The top-level keys (seed, device, num_threads, keep_freed_memory, resume, loggers, progress, precision,
# cuda_graph, plugins) and their defaults are TrainConfig's fields, with their comments there;
# `python train.py --cfg job` prints the composed config.

hydra:
  run:
    dir: outputs/${hydra:runtime.choices.env}/${hydra:runtime.choices.attn}-g${attn.gamma}/seed${seed}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d_%H-%M-%S}
    # one fixed directory per job: <env>/<arm>/seed<k> (<env>: the task where one is given), the
    # other swept overrides after the seed (no time, no job number), so that re-running a sweep
    # with resume=auto finishes it
    subdir: ${maac_task_label:${task},${hydra:runtime.choices.env}}/${maac_arm_label:${arm},${hydra:runtime.choices.attn},${attn.gamma}}/seed${seed}${maac_dir_suffix:${hydra.job.override_dirname}}
  job:
    chdir: false
    config:
      override_dirname:
        exclude_keys:
          - seed
          - env
          - arm
          - task
          - sweep
          - attn
          - attn.gamma
          # the annealed arm's length: like attn.gamma, a run's config holds it, and resume=auto
          # refuses a directory whose run anneals over another length
          - attn.gamma_anneal_episodes
          - resume
          # the budget: a larger one extends the same runs (resume=auto)
          - experiment
          - experiment.episodes
          - num_threads
          - keep_freed_memory
          - env.workers
          - env.mp_start_method
          - progress
          - loggers
          - hydra.sweep.dir
          - hydra/launcher
          - hydra.launcher.n_jobs
