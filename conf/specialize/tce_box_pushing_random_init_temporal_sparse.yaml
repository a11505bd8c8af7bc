# @package _global_
# TCE on random-start temporal_sparse box pushing: the fixed-start task's specialisation (TCE_RL's
# mprl/config/box_push_random_init/*/entire/horeka.yaml pairs the sparse task with the same values)
defaults:
  - tce_box_pushing_temporal_sparse
