"""TorchRL's TensorBoard and Weights & Biases loggers, set up for an erl run directory.

``logger=tensorboard`` writes event files to ``<run dir>/tensorboard`` (``tensorboard --logdir
logs/``); ``logger=wandb`` logs to a W&B run whose id is derived from the run directory, so that a
resumed run continues the same W&B run (``mode: offline`` writes ``<run dir>/wandb`` without an
account; ``wandb sync`` uploads it later). Both are TorchRL loggers (``log_scalar``,
``log_metrics``, ``log_hparams``); only the construction is erl's. They need the ``loggers``
extra: ``pip install -e .[loggers]``.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

__all__ = ["flat_hparams", "tensorboard_logger", "wandb_logger"]


def _need(module: str, extra: str = "loggers") -> None:
    import importlib.util

    if importlib.util.find_spec(module) is None:
        raise ImportError(f"logger needs the {module!r} package: pip install -e .[{extra}] (or pip install {module})")


def flat_hparams(cfg: Any, prefix: str = "") -> dict[str, int | float | str | bool]:
    """A nested config as ``{"algo.policy_lr": 3e-4, ...}`` with scalar values (lists and None as
    text): the form TensorBoard's hparams and W&B's config tables take."""
    from omegaconf import DictConfig, OmegaConf

    if isinstance(cfg, DictConfig):
        cfg = OmegaConf.to_container(cfg, resolve=True, enum_to_str=True)
    out: dict[str, int | float | str | bool] = {}
    for key, value in cfg.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flat_hparams(value, name + "."))
        elif isinstance(value, (bool, int, float, str)):
            out[name] = value
        else:
            out[name] = str(value)
    return out


def tensorboard_logger(run_dir: str | Path, subdir: str = "tensorboard", **_unused: Any):
    """:class:`torchrl.record.loggers.TensorboardLogger` writing to ``run_dir/subdir``."""
    _need("tensorboard")
    from torchrl.record.loggers import TensorboardLogger

    class _Logger(TensorboardLogger):
        def log_hparams(self, cfg) -> None:  # TensorBoard takes flat scalar hparams only
            super().log_hparams(flat_hparams(cfg))

    return _Logger(exp_name=subdir, log_dir=str(Path(run_dir)))


def wandb_logger(run_dir: str | Path, project: str = "erl", mode: str = "online", entity: str | None = None,
                 group: str | None = None, **_unused: Any):
    """:class:`torchrl.record.loggers.WandbLogger` for the run in ``run_dir``.

    Args:
        run_dir: the erl run directory; W&B files go to ``run_dir/wandb``.
        project, entity, group: W&B names (``group`` defaults to the sweep's name, the run dir's
            grandparent, so the seeds of one configuration sit together).
        mode: ``online``, ``offline`` or ``disabled``.
    """
    if mode not in ("online", "offline", "disabled"):
        raise ValueError(f"logger.wandb.mode must be online, offline or disabled, got {mode!r}")
    _need("wandb")
    from torchrl.record.loggers import WandbLogger

    run_dir = Path(run_dir).resolve()
    name = f"{run_dir.parent.name}/{run_dir.name}"  # e.g. tce_bmp_box_pushing_dense/seed_0
    run_id = hashlib.sha1(str(run_dir).encode()).hexdigest()[:16]  # the same W&B run after a resume
    return WandbLogger(exp_name=name, offline=mode == "offline", save_dir=str(run_dir), id=run_id, project=project,
                       entity=entity, group=group or run_dir.parent.parent.name, mode=mode,
                       log_env_packages=False)
