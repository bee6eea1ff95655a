env:
  name: pettingzoo
  backend: pettingzoo
  num_envs: 12
  episode_length: 25
  report_group: null
  options: {}
  factory: pettingzoo.sisl.pursuit_v5:parallel_env
  kwargs:
    max_cycles: 25
  group_map: {}
  scenario: null
  device: cpu
  continuous_actions: false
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
  fused: 'off'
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
  share_critic_params: false
  share_policy_params: false
  standardize_rewards: true
  action_kind: auto
  learn_alpha: false
  target_entropy: null
  alpha_lr: 0.0003
  obs_encoder: null
experiment:
  episodes: 480
  eval_every_episodes: 120
  eval_episodes: 48
  eval_fresh_states: true
  log_every_episodes: 120
  checkpoint_every_updates: 1000
  attention_every_episodes: 120
  attention_samples: 256
  checkpoint_buffer: true
seed: 1
device: cpu
num_threads: 1
resume: null
arm: null
loggers:
- csv
progress: true
precision: fp32
cuda_graph: false
plugins: []
hooks: []
critic:
  _target_: torchrl_sparse_attn.critic.SparseAttentionCritic.from_env
  normalizer: softmax
  gamma: 1.0
  normalizer_kwargs: {}
  hidden_dim: 128
  n_heads: 4
  input_norm: true
  share_params: false
  learn_gamma: false
  gamma_min: 0.001
  gamma_max: 10.0
  fused: 'off'
  return_attention: true
actor:
  _target_: torchrl_sparse_attn.actor.make_maac_actor
  hidden_dim: 128
  share_params: false
  input_norm: true
loss:
  _target_: torchrl_sparse_attn.loss.MAACLoss
  alpha: 0.01
  attention_reg: 0.001
  policy_logit_reg: 0.001
  learn_alpha: false
  target_entropy: null
updater:
  _target_: torchrl_sparse_attn.updater.MAACUpdater
  optim:
    _target_: torchrl_sparse_attn.updater.MAACOptimConfig
    policy_lr: 0.001
    critic_lr: 0.001
    critic_weight_decay: 0.001
    critic_grad_clip_per_agent: 10.0
    policy_grad_clip: 0.5
    scale_shared_grads: true
    tau: 0.001
    gamma_lr: 0.001
    alpha_lr: 0.0003
  device: cpu
  precision: fp32
  cuda_graph: false
evaluator:
  _target_: torchrl_sparse_attn.training.hooks.Evaluator
  episode_length: 25
  seed: 1
  report_group: null
  fresh_states: true
trainer:
  _target_: torchrl_sparse_attn.training.trainer.MAACTrainer
  schedule:
    _target_: torchrl_sparse_attn.training.schedule.MAACSchedule
    episodes: 480
    episode_length: 25
    num_envs: 12
    steps_per_update: 100
    num_updates: 4
    batch_size: 1024
  intervals:
    _target_: torchrl_sparse_attn.training.trainer.Intervals
    log_every_episodes: 120
    eval_every_episodes: 120
    attention_every_episodes: 120
    checkpoint_every_updates: 1000
  buffer_size: 1000000
  standardize_rewards: true
  attention_samples: 256
  checkpoint_buffer: true
  report_group: null
  seed: 1
  progress: true
