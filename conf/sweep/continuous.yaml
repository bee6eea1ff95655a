# @package _global_
# The learning checks of issue #28: continuous VMAS navigation (3 agents; softmax and
# γ-sparsemax γ = 0.1, 3 seeds), SISL pursuit (softmax, 3 seeds) and continuous VMAS balance
# (both arms, seed 0), each run under 10 minutes on a 2-core CPU.
#   python train.py -m +sweep=continuous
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
    dir: runs/continuous
  sweeper:
    params:
      - seed: 0,1,2
        task: vmas_navigation_continuous
        arm: softmax,sparsemax-g0.1
      - seed: 0,1,2
        task: pursuit
        arm: softmax
      - seed: 0
        task: vmas_balance_continuous
        arm: softmax,sparsemax-g0.1
