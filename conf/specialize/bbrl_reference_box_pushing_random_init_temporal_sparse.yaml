# @package _global_
# bbrl_reference on random-start sparse box pushing: what bbrl gets there
defaults:
  - bbrl_box_pushing_random_init_temporal_sparse
