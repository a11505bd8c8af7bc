# 7-DoF Panda box pushing with the temporal_spatial_sparse reward
defaults:
  - /schema/task/box_pushing@_here_
  - _self_
reward: temporal_spatial_sparse
