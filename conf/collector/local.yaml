# episodes in this process (TorchRL's Collector)
defaults:
  - /schema/collector/base@_here_
  - _self_
kind: local
