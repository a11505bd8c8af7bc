# @package _global_
# tce_reference on random-start sparse box pushing: what tce gets there
defaults:
  - tce_box_pushing_random_init_temporal_sparse
