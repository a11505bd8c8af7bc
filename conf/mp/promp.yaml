# ProMP: 8 normalised RBFs per DoF, offset by the start position
defaults:
  - /schema/mp/promp@_here_
  - _self_
num_basis: 8
width_factor: 3.0
start_offset: true
