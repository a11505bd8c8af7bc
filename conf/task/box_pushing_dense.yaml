# 7-DoF Panda box pushing with the dense reward
defaults:
  - /schema/task/box_pushing@_here_
  - _self_
reward: dense
random_start: false
