# @package _global_
# The paper's full budget: 50,000 episodes.
# Typed by TrainConfig.experiment (ExperimentConfig): unknown keys fail at compose time.
experiment:
  # Training episodes (summed over the parallel worlds).
  episodes: 50000
  # Evaluate every this many episodes.
  eval_every_episodes: 1000
  # Episodes per evaluation (greedy and sampled each).
  eval_episodes: 12
  # A log row every this many episodes.
  log_every_episodes: 120
  # Checkpoint after every this many updates (at the next episode boundary).
  checkpoint_every_updates: 2000
  # Save attention weights every this many episodes.
  attention_every_episodes: 1000
  # Buffer samples whose attention weights are saved.
  attention_samples: 256
  # Keep the replay buffer in checkpoints (exact resume).
  checkpoint_buffer: true
