# cheap analytic task: a 2-DoF point mass through one via-point, stopping at the end (2 s, dt 0.02):
# tasks.via_point.ViaPointEnv's defaults
defaults:
  - /schema/task/via_point@_here_
  - _self_
