# BBRL (Otto et al. 2022): episode-level ratio of whole weight vectors, context value net;
# its reference hyperparameters are erl.run.config.AlgoConfig's defaults (38 envs x 4 episodes,
# lr 3e-4, 20 policy / 10 critic epochs, KL trust region 0.05 / 0.001)
defaults:
  - /schema/algo/bbrl@_here_
  - _self_
