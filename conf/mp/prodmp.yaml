# ProDMP: 8 basis + goal per DoF, alpha 10, alpha_phase 3, bandwidth factor 3, auto-scaled basis
defaults:
  - /schema/mp/prodmp@_here_
  - _self_
num_basis: 8
alpha: 10.0
alpha_phase: 3.0
width_factor: 3.0
auto_scale_basis: true
weights_scale: 0.3
goal_scale: 0.3
relative_goal: true
