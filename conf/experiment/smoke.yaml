# @package _global_
# Seconds: every piece (collection, updates, evaluation, logging, checkpoints) at toy size, for tests.
# Typed by TrainConfig: unknown keys fail at compose time.
experiment:
  # Training episodes (summed over the parallel worlds).
  episodes: 16
  # Evaluate every this many episodes.
  eval_every_episodes: 8
  # Episodes per evaluation (greedy and sampled each).
  eval_episodes: 2
  # A log row every this many episodes.
  log_every_episodes: 4
  # Checkpoint after every this many updates (at the next episode boundary).
  checkpoint_every_updates: 4
  # Save attention weights every this many episodes.
  attention_every_episodes: 8
  # Buffer samples whose attention weights are saved.
  attention_samples: 8
env:
  # Four worlds of ten steps keep a smoke run to seconds.
  num_envs: 4
  episode_length: 10
algo:
  # Small batches and networks: the schedule and every code path, not the learning.
  buffer_size: 1000
  batch_size: 32
  steps_per_update: 20
  critic_hidden_dim: 16
  policy_hidden_dim: 16
