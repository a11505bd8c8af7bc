# TorchRL's WandbLogger: one W&B run per erl run (resumes continue it); logger.wandb.mode=offline needs no account
wandb:
  _target_: erl.logging.external.wandb_logger
  project: erl
  mode: online
