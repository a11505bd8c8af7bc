# 7-DoF Panda box pushing with the dense reward and the fixed start (tasks.box_pushing.BoxPushingEnv's defaults)
defaults:
  - /schema/task/box_pushing@_here_
  - _self_
