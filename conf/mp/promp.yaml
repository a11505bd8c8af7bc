# ProMP: 8 normalised RBFs per DoF (width factor 3, offset by the start position: mp.promp.ProMP's defaults)
defaults:
  - /schema/mp/promp@_here_
  - _self_
num_basis: 8
