# @package _global_
# The learning checks of other envs (issue #13): MPE2 simple_spread (N = 3) and VMAS navigation
# (3 agents), softmax and γ-sparsemax γ = 0.1, 3 seeds, each run under 10 minutes; and
# simple_spread with MAAC's own batches (seed 0), which did not learn within that budget.
#   python train.py -m +sweep=environments hydra/launcher=joblib hydra.launcher.n_jobs=2
defaults:
  - override /hydra/sweeper: grids
  # each job's evidence into results/runs/<env>/<arm>/seed<k> when it ends
  - override /hydra/callbacks: export_evidence

resume: auto
num_threads: 1
precision: fp32
experiment:
  checkpoint_every_updates: 1000

hydra:
  sweep:
    dir: runs/environments
  sweeper:
    params:
      - seed: 0
        task: simple_spread_batch1024
        arm: softmax,sparsemax-g0.1
      - seed: 0,1,2
        task: simple_spread,vmas_navigation
        arm: softmax,sparsemax-g0.1
