# BBRL (Otto et al. 2022): episode-level ratio of whole weight vectors, context value net
defaults:
  - /schema/algo/bbrl@_here_
  - _self_
num_envs: 38
episodes_per_env: 4
policy_lr: 3.0e-4
critic_lr: 3.0e-4
weight_decay: 5.0e-5
policy_epochs: 20
critic_epochs: 10
trust_region: kl
mean_bound: 0.05
cov_bound: 0.001
entropy_schedule: null
critic:
  hidden: [256, 256]
