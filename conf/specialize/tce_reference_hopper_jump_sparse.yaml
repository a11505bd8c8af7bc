# @package _global_
# tce_reference on the sparse hopper jump, the task TCE_RL's hopper config trains on
# (mprl/config/hopper_jump/tcp/entire/shared.yaml: env_id fancy_ProDMP_TCE/HopperJumpSparse-v0): its values
defaults:
  - tce_reference_hopper_jump
