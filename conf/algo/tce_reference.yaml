# TCE with the reference's values where they differ from conf/algo/tce.yaml: TCE_RL's
# mprl/config/box_push_random_init/tcp/entire/shared.yaml and the code it runs (its other values are tce.yaml's already)
defaults:
  - tce
  - _self_
loss:
  # segment covariance regulariser 1e-4 x the batch's largest segment variance (relative_noise 1e-4 is
  # TCELoss's default): mprl/rl/policy/temporal_correlated_policy.py log_prob calls mp_pytorch 0.1.4's
  # ProDMP.get_traj_pos_cov (reg=1e-4)
  noise_rule: relative
