# the batch's episodes split over `workers` processes (TorchRL's MultiSyncCollector)
defaults:
  - /schema/collector/base@_here_
  - _self_
kind: multiprocess
workers: 2
