"""Episodic execution helpers: the boundary values an MP takes from a task's start state.

Episodes are collected by TorchRL's collectors over :class:`erl.collect.episodic_env.EpisodicEnv`
(one step = one episode, action = the MP weights).
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["boundary_values", "WEIGHTS_KEY"]

WEIGHTS_KEY = "weights"


def boundary_values(mp, init_pos: Tensor, init_vel: Tensor) -> dict[str, Tensor]:
    """The boundary values ``mp`` needs, taken from the start state (end velocity 0, end position unset).

    Only the names in ``mp.required_values`` are returned, so every MP receives exactly
    what its boundary conditions use.
    """
    available = {"init_pos": init_pos, "init_vel": init_vel, "end_vel": torch.zeros_like(init_vel)}
    required = tuple(getattr(mp, "required_values", ()))
    missing = [name for name in required if name not in available]
    if missing:
        raise ValueError(
            f"{type(mp).__name__} needs boundary values {missing} that the task's start state does not give; "
            f"choose boundary conditions from {sorted(available)} in conf/mp/"
        )
    return {name: available[name] for name in required}
