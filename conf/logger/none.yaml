# no logger beyond metrics.csv (always written), the resolved config and checkpoints
