# TCE (Li et al. 2024): segment-wise ratio from MP marginals, step value net on GAE targets;
# what differs from the shared defaults (erl.run.config.AlgoConfig, erl.algos.tce.TCELoss: 25 segments of 4 steps)
defaults:
  - /schema/algo/tce@_here_
  - _self_
critic_lr: 1.0e-3
policy_epochs: 50
critic_epochs: 50
cov_bound: 0.0005
entropy_schedule: linear
