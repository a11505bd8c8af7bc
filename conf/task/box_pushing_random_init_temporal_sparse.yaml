# 7-DoF Panda box pushing with the temporal_sparse reward and a random start: fancy_gym's
# fancy/BoxPushingRandomInitTemporalSparse-v0 (fancy_gym/envs/__init__.py), the sparse task of TCE_RL's
# mprl/config/box_push_random_init/{tcp,bbrl}/entire/*.yaml
defaults:
  - /schema/task/box_pushing@_here_
  - _self_
reward: temporal_sparse   # BoxPushingTemporalSparse in fancy_gym/envs/mujoco/box_pushing/box_pushing_env.py
random_start: true        # random_init=True in fancy_gym/envs/__init__.py: box start pose uniform in the goal region
