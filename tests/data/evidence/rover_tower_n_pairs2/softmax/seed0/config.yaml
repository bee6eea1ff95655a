env:
  name: rover_tower
  backend: vectorized
  num_envs: 4
  episode_length: 10
  report_group: rover
  options:
    n_pairs: 2
  factory: null
  kwargs: {}
  group_map: {}
  scenario: null
  device: cpu
attn:
  normalizer: softmax
  gamma: 1.0
  options: {}
  gamma_schedule: constant
  gamma_final: null
  gamma_anneal_episodes: 0
  learn_gamma: false
  gamma_lr: 0.001
  gamma_min: 0.001
  gamma_max: 10.0
algo:
  buffer_size: 1000
  batch_size: 32
  steps_per_update: 20
  num_updates: 4
  discount: 0.99
  tau: 0.001
  policy_lr: 0.001
  critic_lr: 0.001
  critic_weight_decay: 0.001
  alpha: 0.01
  attention_reg: 0.001
  policy_logit_reg: 0.001
  critic_hidden_dim: 16
  policy_hidden_dim: 16
  attention_heads: 4
  critic_grad_clip_per_agent: 10.0
  policy_grad_clip: 0.5
  scale_shared_grads: true
  input_norm: true
  share_critic_params: false
  share_policy_params: false
  standardize_rewards: true
experiment:
  episodes: 16
  eval_every_episodes: 8
  eval_episodes: 2
  log_every_episodes: 4
  checkpoint_every_updates: 4
  attention_every_episodes: 4
  attention_samples: 8
  checkpoint_buffer: true
seed: 0
device: cpu
num_threads: 0
resume: null
loggers:
- csv
progress: false
precision: fp32
cuda_graph: false
plugins: []
