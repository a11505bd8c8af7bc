"""Joint velocity bounds inside BBRL and TCE: a differentiable penalty on BMP's velocity control
points, and a dense check of what was executed.

By the convex-hull property of B-splines, each velocity ``ẏ_d(t)`` lies in the hull of the
velocity control points ``c'_{i,d} / T``, so ``max_i |c'_{i,d}| / T ≤ v_max,d`` bounds the whole
trajectory (Sec. III-C of [1]; [1] names its use inside RL as future work). ``mode="penalty"``
adds to the policy loss

.. math::
    \\text{loss\\_kinodynamic} = \\text{coeff} \\cdot \\frac{1}{N} \\sum_n \\sum_{i,d}
        \\max(|c'_{i,d}(w_θ^n)| / T - v_{max,d}, 0)^2,
    \\qquad w_θ^n = μ_θ(c_n) + L_θ(c_n) L_{old}(c_n)^{-1} (w^n - μ_{old}(c_n)),

the current policy's version of each executed weight vector (the same noise; at ``θ = θ_old``
it is the executed vector), so the gradient moves the mean and the covariance out of violation.

References:
    [1] Liao, W. et al. (2024). BMP: Bridging the Gap between B-Spline and Movement Primitives.
        arXiv:2411.10336.
"""

from __future__ import annotations

import torch
from torch import Tensor

from erl.collect.execution import boundary_values

__all__ = ["KINODYNAMIC_MODES", "check_mode", "same_noise_weights", "velocity_penalty", "velocity_violations"]

#: ``none``: no bound; ``penalty``: the loss term above (a bijective bounded map with an exact
#: likelihood, ``hard``, is not built yet)
KINODYNAMIC_MODES = ("none", "penalty")


def check_mode(mode: str, mp, max_vel) -> Tensor | None:
    """Validate a kinodynamic setting; returns ``max_vel`` as a tensor (None for ``none``)."""
    if mode not in KINODYNAMIC_MODES:
        raise ValueError(f"algo.kinodynamic must be one of {list(KINODYNAMIC_MODES)}, got {mode!r}")
    if mode == "none":
        return None
    if not hasattr(mp, "velocity_control_points"):
        raise ValueError(f"algo.kinodynamic={mode!r} bounds BMP's velocity control points; {type(mp).__name__} "
                         "has none (its trajectories have no convex-hull bound): use mp=bmp or algo.kinodynamic=none")
    if max_vel is None:
        raise ValueError(f"algo.kinodynamic={mode!r} needs velocity limits: set algo.max_vel=[...] (one per DoF) "
                         "or use a task with joint_vel_limits")
    limit = torch.as_tensor(max_vel, dtype=torch.float64).flatten()
    if limit.numel() not in (1, mp.num_dof) or not torch.isfinite(limit).all() or (limit <= 0).any():
        raise ValueError(f"algo.max_vel must be 1 or {mp.num_dof} positive finite numbers, got {limit.tolist()}")
    return limit


def same_noise_weights(weights: Tensor, old_mean: Tensor, old_tril: Tensor, mean: Tensor, tril: Tensor) -> Tensor:
    """``μ + L L_old⁻¹ (w − μ_old)`` ``[N, P]``: the executed weights under another Gaussian, same noise."""
    eps = torch.linalg.solve_triangular(old_tril, (weights - old_mean).unsqueeze(-1), upper=False)
    return mean + (tril @ eps).squeeze(-1)


def velocity_penalty(mp, weights: Tensor, init_pos: Tensor, init_vel: Tensor, max_vel: Tensor) -> Tensor:
    """Mean over episodes of ``Σ_{i,d} max(|c'_{i,d}| / T − v_max,d, 0)²`` (BMP's velocity control points)."""
    bv = boundary_values(mp, init_pos.to(weights), init_vel.to(weights))
    return mp.velocity_bound_penalty(weights, max_vel.to(weights), **bv).mean()


@torch.no_grad()
def velocity_violations(mp, weights: Tensor, init_pos: Tensor, init_vel: Tensor, max_vel: Tensor,
                        times_per_second: int = 500) -> Tensor:
    """``[N]`` bool: the desired trajectory of ``weights`` exceeds ``max_vel`` somewhere, checked at
    ``times_per_second`` points per second over the whole episode (10× box pushing's control rate)."""
    num = max(2, int(mp.duration * times_per_second) + 1)
    times = torch.linspace(mp.t0, mp.t0 + mp.duration, num, dtype=weights.dtype, device=weights.device)
    vel = mp.trajectory(weights, times, **boundary_values(mp, init_pos.to(weights), init_vel.to(weights))).vel
    return (vel.abs() > max_vel.to(weights)).flatten(1).any(-1)
