# SparseMAAC for continuous (Box) actions: MAAC's hyperparameters with tanh-Gaussian policies,
# reparameterized policy gradients and a temperature tuned toward a target entropy (SAC's
# -dims per agent), since MAAC's fixed alpha = 0.01 is scaled for discrete entropies:
#   python train.py env=vmas env.scenario=navigation env.continuous_actions=true algo=maac_continuous
# A Box env trains continuously with algo=maac too (algo.action_kind=auto), at the fixed alpha.
defaults:
  - algo_schema
  - _self_

# refuse an env with discrete actions
action_kind: continuous
learn_alpha: true
# the temperature's start and learning rate
alpha: 0.05
alpha_lr: 0.001
