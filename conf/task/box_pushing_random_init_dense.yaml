# 7-DoF Panda box pushing with the dense reward and a random start: fancy_gym's
# fancy/BoxPushingRandomInitDense-v0 (fancy_gym/envs/__init__.py), the task of TCE_RL's
# mprl/config/box_push_random_init/{tcp,bbrl}/entire/*.yaml
defaults:
  - /schema/task/box_pushing@_here_
  - _self_
random_start: true        # random_init=True in fancy_gym/envs/__init__.py: box start pose uniform in the goal region
