# TorchRL's TensorboardLogger: event files in <run dir>/tensorboard (view: tensorboard --logdir logs/)
tensorboard:
  _target_: erl.logging.external.tensorboard_logger
