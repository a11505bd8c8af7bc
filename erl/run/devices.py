"""The training device: checked before any work, with what to do when it is not there."""

from __future__ import annotations

import torch

__all__ = ["resolve_device"]

_CUDA_INSTALL = ("install a CUDA build of PyTorch, e.g. `pip install torch==2.13.0 --index-url "
                 "https://download.pytorch.org/whl/cu128` (pick the CUDA version of your driver), then reinstall erl")


def resolve_device(name: str) -> torch.device:
    """``torch.device(name)`` if this machine can run on it, else a ValueError saying why and what to do.

    The physics always runs on CPU threads; the device holds the networks and their updates.
    """
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError) as err:
        raise ValueError(f"device={name!r} is not a device; use cpu, cuda or cuda:N ({err})") from None
    if device.type == "cpu":
        return device
    if device.type == "cuda":
        if torch.version.cuda is None:
            raise ValueError(f"device={name!r}, but this PyTorch ({torch.__version__}) was built without CUDA: "
                             f"{_CUDA_INSTALL}; or train with device=cpu")
        if not torch.cuda.is_available():
            raise ValueError(f"device={name!r}, but PyTorch sees no CUDA GPU (driver missing or CUDA_VISIBLE_DEVICES "
                             "hides them); check `nvidia-smi`, or train with device=cpu")
        count = torch.cuda.device_count()
        if device.index is not None and device.index >= count:
            raise ValueError(f"device={name!r}, but this machine has {count} CUDA GPU(s): cuda:0..cuda:{count - 1}")
        return device
    if device.type == "mps" and torch.backends.mps.is_available():
        return device
    raise ValueError(f"device={name!r} is not available here; erl trains on cpu or cuda[:N]")
