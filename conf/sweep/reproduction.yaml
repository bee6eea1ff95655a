# @package _global_
# The reproduction (issues #4 and #24): MAAC (softmax) against γ-sparsemax on CTC, Rover-Tower
# and Grouped CTC, 39 runs. One grid per task (conf/task/: the env, its budget and evaluation
# cadence), its arms times its seeds, the seed first (slowest): each comparison fills in seed
# by seed. Run again, it skips the finished runs and resumes the others (resume=auto):
#   python train.py -m +sweep=reproduction hydra/launcher=joblib hydra.launcher.n_jobs=2
defaults:
  - override /hydra/sweeper: grids
  # each job's evidence into results/runs/<env>/<arm>/seed<k> when it ends
  - override /hydra/callbacks: export_evidence

resume: auto
# one torch thread a run, the updates in float32: as every run of the evidence was trained
num_threads: 1
precision: fp32
experiment:
  checkpoint_every_updates: 1000

hydra:
  sweep:
    dir: runs/reproduction
  sweeper:
    params:
      # MAAC's own task; five seeds a curve, as the paper's Fig. 3a
      - seed: range(5)
        task: treasure_collection
        arm: softmax,sparsemax-g0.1
      - seed: 0,1,2
        task: rover_tower
        arm: softmax,sparsemax-g0.1,sparsemax-g1,sparsemax-g0.01
      - seed: range(5)
        task: grouped_treasure_collection
        arm: softmax,sparsemax-g1,sparsemax-g0.1
      # issue #24: does either arm come to attend to its team given 3x the budget?
      - seed: 0
        task: grouped_treasure_collection_6000
        arm: softmax,sparsemax-g0.1
