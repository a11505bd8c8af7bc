# B-spline MP: 9 control points per DoF in total, end velocity 0 fixed (degree 3 and start
# pos+vel are mp.bmp.BMP's defaults)
defaults:
  - /schema/mp/bmp@_here_
  - _self_
num_basis: 9
end: vel
# control points move 0.5 rad per unit weight: with the policy's initial std 1 this starts box
# pushing where ProDMP (weights_scale 0.3) starts. Over 152 prior episodes: return -296 vs
# -305 for ProDMP, energy 79 vs 68; weights_scale 1.0 gave -652 (mostly joint-velocity penalties)
weights_scale: 0.5
