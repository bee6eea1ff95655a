# @package _global_
# A short run that learns clearly on Rover-Tower within 10 minutes on a 2-core machine
# (MAAC's schedule and hyperparameters, the vectorized backend for collection).
# Typed by TrainConfig: unknown keys fail at compose time.
experiment:
  # Training episodes (summed over the parallel worlds).
  episodes: 1800
  # Evaluate every this many episodes.
  eval_every_episodes: 300
  # Episodes per evaluation (greedy and sampled each); one episode's return varies by ~40.
  eval_episodes: 48
  # A log row every this many episodes.
  log_every_episodes: 60
  # Checkpoint after every this many updates (at the next episode boundary).
  checkpoint_every_updates: 600
  # Save attention weights every this many episodes.
  attention_every_episodes: 300
env:
  # Same dynamics as the pettingzoo backend (tested), ~50x faster collection.
  backend: vectorized
