# @package _global_
# Beyond the paper (issue #14): Rover-Tower at 16 and 32 agents (shared parameters), and γ
# learned per head or annealed (from 1 to 0.01 over the first half of the budget) on
# Rover-Tower with the reproduction's budget and seeds.
#   python train.py -m +sweep=beyond hydra/launcher=joblib hydra.launcher.n_jobs=2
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
    dir: runs/beyond
  sweeper:
    params:
      - seed: 0,1
        task: rover_tower_n_pairs8
        arm: softmax,sparsemax-g0.1,sparsemax-learned
      - seed: 0,1
        task: rover_tower_n_pairs16
        arm: softmax,sparsemax-g0.1
      - seed: 0,1,2
        task: rover_tower
        arm: sparsemax-learned
      - seed: 0,1,2
        task: rover_tower
        arm: sparsemax-annealed
        attn.gamma_anneal_episodes: 5004
