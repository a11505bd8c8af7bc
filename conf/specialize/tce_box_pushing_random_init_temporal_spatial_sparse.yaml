# @package _global_
# TCE on random-start temporal_spatial_sparse box pushing: the fixed-start task's specialisation
# (TCE_RL's mprl/config/box_push_random_init/ has no temporal-spatial-sparse run to take values from)
defaults:
  - tce_box_pushing_temporal_spatial_sparse
