"""Importance-weighted surrogate objectives: plain ratio and PPO's clipped ratio.

Written by hand because TorchRL's ``ClipPPOLoss`` works on step-wise actions and
``log_prob`` keys of a probabilistic actor, while BBRL's ratio is over whole weight
vectors and TCE's over segment marginals of the MP's trajectory distribution.

.. math::
    J = \\frac{1}{N} \\sum_i \\min\\big(\\rho_i A_i,\\ \\operatorname{clip}(\\rho_i, 1-ε, 1+ε) A_i\\big),
    \\qquad \\rho_i = \\exp(\\log π(a_i) - \\log π_{old}(a_i))

(Eq. (7) of Schulman et al., "Proximal Policy Optimization Algorithms", 2017.)
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["surrogate"]


def surrogate(log_ratio: Tensor, advantage: Tensor, clip_eps: float | None = None) -> tuple[Tensor, dict[str, Tensor]]:
    """Mean of ``ratio · A`` (``clip_eps=None``) or of PPO's clipped objective.

    Args:
        log_ratio: ``[*B]`` log π_new − log π_old of the taken actions.
        advantage: ``[*B]`` advantages (no gradient).
        clip_eps: PPO's ε, or None for the unclipped ratio.

    Returns:
        ``(objective, stats)``: the scalar objective to *maximise* and detached
        ``ratio_mean``, ``ratio_max``, ``clip_fraction``, ``approx_kl`` (Schulman's k3 estimator).
    """
    if log_ratio.shape != advantage.shape:
        raise ValueError(f"log_ratio {tuple(log_ratio.shape)} and advantage {tuple(advantage.shape)} must match")
    ratio = torch.exp(log_ratio)
    advantage = advantage.detach()
    if clip_eps is None:
        objective = (ratio * advantage).mean()
        clipped = torch.zeros_like(ratio, dtype=torch.bool)
    else:
        clipped_ratio = ratio.clamp(1.0 - clip_eps, 1.0 + clip_eps)
        objective = torch.minimum(ratio * advantage, clipped_ratio * advantage).mean()
        clipped = (ratio - 1.0).abs() > clip_eps
    with torch.no_grad():
        stats = {
            "ratio_mean": ratio.mean(),
            "ratio_max": ratio.max(),
            "clip_fraction": clipped.float().mean(),
            "approx_kl": ((ratio - 1.0) - log_ratio).mean(),
        }
    return objective, stats
