# cheap analytic task: point mass through a via-point, stop at the end (2 s, dt 0.02)
defaults:
  - /schema/task/via_point@_here_
  - _self_
num_dof: 2
num_via: 1
duration: 2.0
dt: 0.02
