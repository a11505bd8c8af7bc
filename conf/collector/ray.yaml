# the batch's episodes split over `workers` Ray actors (TorchRL's RayCollector; pip install erl[ray]);
# a local Ray cluster unless address= names one (e.g. collector.address=auto)
defaults:
  - /schema/collector/base@_here_
  - _self_
kind: ray
workers: 2
