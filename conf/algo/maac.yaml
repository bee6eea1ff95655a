# MAAC's hyperparameters, as the reference code's final defaults (SparseMAAC keeps them all).
defaults:
  - algo_schema
  - _self_

# Replay buffer capacity in transitions.
buffer_size: 1000000
# Transitions per update.
batch_size: 1024
# Collected transitions between two rounds of updates.
steps_per_update: 100
# Updates per round (critic step, policy step, target update).
num_updates: 4
# Discount of the critic target.
discount: 0.99
# Polyak factor of the target networks.
tau: 0.001
# Adam learning rate of the policies.
policy_lr: 0.001
# Adam learning rate of the critic.
critic_lr: 0.001
# Adam weight decay of the critic.
critic_weight_decay: 0.001
# Entropy temperature (1 / reward_scale with reward_scale = 100).
alpha: 0.01
# Attention-logit regularizer coefficient.
attention_reg: 0.001
# Policy-logit regularizer coefficient.
policy_logit_reg: 0.001
# Critic hidden width.
critic_hidden_dim: 128
# Policy hidden width.
policy_hidden_dim: 128
# Attention heads.
attention_heads: 4
# Critic gradient-norm clip per agent (the clip is this times the number of agents).
critic_grad_clip_per_agent: 10.0
# Per-policy gradient-norm clip.
policy_grad_clip: 0.5
# Scale shared critic gradients by 1 / number of agents.
scale_shared_grads: true
# BatchNorm(affine=False) on network inputs.
input_norm: true
# Share critic parameters across the agents of a group.
share_critic_params: false
# Share policy parameters across the agents of a group.
share_policy_params: false
# Per-agent reward standardization over the buffer at every sample.
standardize_rewards: true
