# fancy_gym's HopperJump-v0 on gymnasium's hopper: jump as high as possible, then land near the goal
# (2 s, 250 steps of 8 ms, 3-DoF joint-space MP through a PD law); tasks.hopper_jump.HopperJumpEnv's defaults
defaults:
  - /schema/task/hopper_jump@_here_
  - _self_
