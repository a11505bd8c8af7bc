# TCE (Li et al. 2024): segment-wise ratio from MP marginals, step value net on GAE targets
defaults:
  - /schema/algo/tce@_here_
  - _self_
num_envs: 38
episodes_per_env: 4
policy_lr: 3.0e-4
critic_lr: 1.0e-3
weight_decay: 5.0e-5
policy_epochs: 50
critic_epochs: 50
trust_region: kl
mean_bound: 0.05
cov_bound: 0.0005
entropy_schedule: linear
target_entropy: 0.0
loss:
  num_points: 25
  interval: 4
  gamma: 1.0
  lmbda: 0.95
critic:
  hidden: [256, 256]
