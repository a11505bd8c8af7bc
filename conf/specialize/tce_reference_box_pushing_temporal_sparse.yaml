# @package _global_
# tce_reference on sparse box pushing: what tce gets there
defaults:
  - tce_box_pushing_temporal_sparse
