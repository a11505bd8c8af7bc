# @package _global_
# bbrl_reference on sparse box pushing: what bbrl gets there
defaults:
  - bbrl_box_pushing_temporal_sparse
