# ProDMP as in TCE's box pushing: 8 basis + goal per DoF, alpha 10, basis rescaled for RL, weights
# and relative goal scaled by 0.3 (alpha_phase 3 and width factor 3 are mp.prodmp.ProDMP's defaults)
defaults:
  - /schema/mp/prodmp@_here_
  - _self_
num_basis: 8
alpha: 10.0
auto_scale_basis: true
weights_scale: 0.3
goal_scale: 0.3
relative_goal: true
