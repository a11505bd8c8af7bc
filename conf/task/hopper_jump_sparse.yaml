# fancy_gym's HopperJumpSparse-v0 (TCE's and TOP-ERL's fancy_ProDMP_TCE/HopperJumpSparse-v0): hopper_jump's
# episode with the reward given at its last step only (largest torso height, landing and final distance to
# the goal, health); tasks.hopper_jump.HopperJumpSparseEnv's defaults
defaults:
  - /schema/task/hopper_jump_sparse@_here_
  - _self_
