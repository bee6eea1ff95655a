env:
  name: rover_tower
  backend: vectorized
  num_envs: 12
  episode_length: 25
  report_group: rover
  options:
    n_pairs: 16
  factory: null
  kwargs: {}
  group_map: {}
  scenario: null
  device: cpu
attn:
  normalizer: sparsemax
  gamma: 0.1
  options: {}
  gamma_schedule: constant
  gamma_final: null
  gamma_anneal_episodes: 0
  learn_gamma: false
  gamma_lr: 0.001
  gamma_min: 0.001
  gamma_max: 10.0
algo:
  buffer_size: 1000000
  batch_size: 1024
  steps_per_update: 100
  num_updates: 4
  discount: 0.99
  tau: 0.001
  policy_lr: 0.001
  critic_lr: 0.001
  critic_weight_decay: 0.001
  alpha: 0.01
  attention_reg: 0.001
  policy_logit_reg: 0.001
  critic_hidden_dim: 128
  policy_hidden_dim: 128
  attention_heads: 4
  critic_grad_clip_per_agent: 10.0
  policy_grad_clip: 0.5
  scale_shared_grads: true
  input_norm: true
  share_critic_params: true
  share_policy_params: true
  standardize_rewards: true
experiment:
  episodes: 2004
  eval_every_episodes: 300
  eval_episodes: 48
  log_every_episodes: 120
  checkpoint_every_updates: 1000
  attention_every_episodes: 300
  attention_samples: 256
  checkpoint_buffer: true
seed: 1
device: cpu
num_threads: 1
resume: null
loggers:
- csv
progress: true
precision: fp32
cuda_graph: false
plugins: []
