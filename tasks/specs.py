"""The specs every episodic task shares (tasks.protocol.EpisodicTask's reset outputs)."""

from __future__ import annotations

import torch
from torchrl.data import Composite, Unbounded

__all__ = ["start_spec"]


def start_spec(n: int, obs_dim: int, context_dim: int, num_dof: int, device: torch.device | str | None = None) -> Composite:
    """The observation spec of an episodic task's reset for ``n`` episodes: ``observation`` ``[n, obs_dim]``,
    ``context`` ``[n, context_dim]``, and the MP's start state ``init_pos``, ``init_vel`` ``[n, num_dof]``
    (float32)."""
    return Composite(
        observation=Unbounded(shape=(n, obs_dim), dtype=torch.float32, device=device),
        context=Unbounded(shape=(n, context_dim), dtype=torch.float32, device=device),
        init_pos=Unbounded(shape=(n, num_dof), dtype=torch.float32, device=device),
        init_vel=Unbounded(shape=(n, num_dof), dtype=torch.float32, device=device),
        shape=(n,), device=device,
    )
