# 7-DoF Panda box pushing with the temporal_spatial_sparse reward and a random start: fancy_gym's
# fancy/BoxPushingRandomInitTemporalSpatialSparse-v0 (fancy_gym/envs/__init__.py)
defaults:
  - /schema/task/box_pushing@_here_
  - _self_
reward: temporal_spatial_sparse  # BoxPushingTemporalSpatialSparse in fancy_gym/envs/mujoco/box_pushing/box_pushing_env.py
random_start: true        # random_init=True in fancy_gym/envs/__init__.py: box start pose uniform in the goal region
