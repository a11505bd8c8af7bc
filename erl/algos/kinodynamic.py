"""Joint velocity bounds inside BBRL and TCE: a differentiable penalty on BMP's velocity control
points (``penalty``), a bounded bijection of the weights that every executed trajectory satisfies
by construction (``hard``), and a dense check of what was executed.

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

``mode="hard"`` (:class:`VelocityBound`): the policy's Gaussian stays over BMP weights ``w̃`` (the
*latent plan*), and the episode executes ``w = h(w̃)``, which squashes each free velocity control
point into the bound,

.. math::
    v = A w̃ + b \\;\\mapsto\\; v' = v_{max} \\tanh(v / v_{max}), \\qquad h(w̃) = w̃ + A^{-1} (v' - v),

per DoF (``v_max`` less a margin of 1e-3 of it, against float32 rounding of the executed
trajectory), where ``A`` (square, invertible) maps the weights to the velocity control points that
the boundary conditions leave free and ``b`` holds the fixed ones' contribution (start and end
velocity). ``h`` is a bijection onto the weights whose free velocity control points lie in
``(-v_max, v_max)``; with a start velocity inside the bound, every velocity control point does,
so by the convex hull ``|ẏ(t)| < v_max`` at every ``t`` of every executed trajectory. The
likelihoods stay exact: ``h`` does not depend on the policy, so the density of the executed
weights, ``p(w) = N(w̃; μ, Σ) / |det ∂h/∂w̃|`` with ``log|det ∂h/∂w̃| = Σ log sech²(v / v_max)``
(``∂h/∂w̃ = A⁻¹ diag(sech²(v/v_max)) A``), has the Jacobian cancel in every ratio of a new and
an old policy. BBRL's ratio of whole parameter vectors and TCE's segment ratios are therefore the
ratios of the latent plan's Gaussian (whole vector, or the marginals of its trajectory at the
segment points), and the latent plan is a function of the executed one (``w̃ = h⁻¹(w)``), so both
trainers run unchanged on it (TCE evaluates its segment marginals at the latent plan's positions).
tests/erl/test_kinodynamic_hard.py checks the bound on dense grids, the log-determinant against
autograd, and the density against Monte Carlo.

Re-planned episodes (``algo.replan_every``): decision ``k`` plans with its own MP (the episode's MP
re-planned at ``t_k``), so :class:`DecisionBounds` holds one :class:`VelocityBound` per decision,
:func:`decision_velocity_penalty` takes each row's control points from its decision's MP, and
:func:`decision_velocity_violations` checks each decision over the interval it ran. ``hard`` then
bounds every plan whose start velocity is inside the bound, which ``condition_on="desired"``
guarantees (each plan starts at the previous bounded plan's desired state).

References:
    [1] Liao, W. et al. (2024). BMP: Bridging the Gap between B-Spline and Movement Primitives.
        arXiv:2411.10336.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from erl.collect.execution import boundary_values
from erl.collect.replanning_env import decision_rows

__all__ = ["KINODYNAMIC_MODES", "VelocityBound", "DecisionBounds", "check_mode", "same_noise_weights",
           "velocity_penalty", "decision_velocity_penalty", "velocity_violations", "decision_velocity_violations"]

#: ``none``: no bound; ``penalty``: the loss term above; ``hard``: :class:`VelocityBound`
KINODYNAMIC_MODES = ("none", "penalty", "hard")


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


def decision_velocity_penalty(mps, weights: Tensor, init_pos: Tensor, init_vel: Tensor, decision: Tensor,
                              max_vel: Tensor) -> Tensor:
    """:func:`velocity_penalty` of re-planned decisions: row ``i``'s control points are those of
    decision ``decision[i]``'s MP (``mps[k]``, its own duration and start state); the mean over all rows."""
    total = weights.new_zeros(())
    for k, rows in decision_rows(decision):
        total = total + velocity_penalty(mps[k], weights[rows], init_pos[rows], init_vel[rows], max_vel) * rows.numel()
    return total / weights.shape[0]


@torch.no_grad()
def velocity_violations(mp, weights: Tensor, init_pos: Tensor, init_vel: Tensor, max_vel: Tensor,
                        times_per_second: int = 500, until: float | None = None) -> Tensor:
    """``[N]`` bool: the desired trajectory of ``weights`` exceeds ``max_vel`` somewhere, checked at
    ``times_per_second`` points per second from the MP's start to ``until`` (default its end: the
    whole episode; a re-planned decision's MP is executed only up to the next replanning point), 10×
    box pushing's control rate by default."""
    end = mp.t0 + mp.duration if until is None else float(until)
    num = max(2, int((end - mp.t0) * times_per_second) + 1)
    times = torch.linspace(mp.t0, end, num, dtype=weights.dtype, device=weights.device)
    vel = mp.velocity(weights, times, **boundary_values(mp, init_pos.to(weights), init_vel.to(weights)))
    return (vel.abs() > max_vel.to(weights)).flatten(1).any(-1)


@torch.no_grad()
def decision_velocity_violations(mps, weights: Tensor, init_pos: Tensor, init_vel: Tensor, decision: Tensor,
                                 max_vel: Tensor, interval: float, maps=None, times_per_second: int = 500) -> Tensor:
    """:func:`velocity_violations` of re-planned decisions ``[N · K]`` (rows of
    :func:`erl.collect.replanning_env.decisions`): row ``i`` executed decision ``decision[i]``'s MP
    (``mps[k]``) with its weights (through ``maps[k]`` in hard mode) from its start state, for
    ``interval`` seconds, the span checked."""
    out = torch.zeros(weights.shape[0], dtype=torch.bool, device=weights.device)
    for k, rows in decision_rows(decision):
        mp, w = mps[k], weights[rows]
        if maps is not None:
            w = maps[k](w, init_pos[rows], init_vel[rows])
        out[rows] = velocity_violations(mp, w, init_pos[rows], init_vel[rows], max_vel, times_per_second,
                                        until=mp.t0 + interval)
    return out


class VelocityBound(torch.nn.Module):
    """``mode="hard"``: ``h(w̃)``, the weights whose free velocity control points are those of ``w̃``
    squashed by ``v_max tanh(· / v_max)`` (see the module docstring).

    Args:
        mp: a BMP whose free velocity control points are as many as its weights per DoF (start
            ``pos+vel`` with end ``vel`` or ``pos+vel``, or no end condition with one more fixed
            start; any baseline without a learned goal).
        max_vel: ``[D]`` or one bound for all DoFs (units/s).
        margin: the control points are squashed into ``(1 - margin) v_max``, so that float32
            rounding of the executed trajectory (~1e-6 of it) cannot reach ``v_max`` itself.
    """

    def __init__(self, mp, max_vel, margin: float = 1e-3):
        super().__init__()
        limit = check_mode("hard", mp, max_vel)
        self.mp = mp
        W = mp.num_weights
        coef = mp._coef[:, :W].to(torch.float64)  # control points per unit weight (one DoF)
        A = mp._d1.to(torch.float64) @ coef / mp.duration  # velocity control points per unit weight [n-1, W]
        rows = torch.nonzero(A.abs().sum(1) > 0).flatten()
        A_free = A[rows]
        if A_free.shape[0] != W or torch.linalg.matrix_rank(A_free) < W:
            raise ValueError(f"algo.kinodynamic='hard' needs a BMP whose free velocity control points are as many as "
                             f"its {W} weights per DoF, got {A_free.shape[0]} (start={mp.start!r}, end={mp.end!r}, "
                             f"baseline={mp.baseline!r}); use start=pos+vel with end=vel")
        self.register_buffer("rows", rows)
        self.register_buffer("A_inv", torch.linalg.inv(A_free))  # [W, W]
        if not 0.0 <= margin < 1.0:
            raise ValueError(f"margin must be in [0, 1), got {margin!r}")
        self.register_buffer("max_vel", limit.expand(mp.num_dof).clone())  # [D], the bound checked
        self.register_buffer("squash_vel", self.max_vel * (1.0 - margin))  # [D], the bound the squash reaches

    def _free_velocity(self, params: Tensor, init_pos: Tensor, init_vel: Tensor) -> Tensor:
        """``v`` ``[*B, D, W]``: the free velocity control points of ``params``."""
        bv = boundary_values(self.mp, init_pos.to(params), init_vel.to(params))
        vcp = self.mp.velocity_control_points(params, **bv)  # [*B, n-1, D]
        return vcp[..., self.rows, :].transpose(-1, -2)

    def forward(self, params: Tensor, init_pos: Tensor, init_vel: Tensor) -> Tensor:
        """The executed weights ``h(params)`` ``[*B, P]`` of latent weights ``params``."""
        v = self._free_velocity(params, init_pos, init_vel)
        vmax = self.squash_vel.to(v).unsqueeze(-1)  # [D, 1]
        dv = vmax * torch.tanh(v / vmax) - v
        # a weight changes a control point by weights_scale; A maps weights (already scaled) to v
        return params + (dv @ self.A_inv.to(v).T).flatten(-2)

    def inverse(self, params: Tensor, init_pos: Tensor, init_vel: Tensor) -> Tensor:
        """``h⁻¹``: the latent weights of executed weights ``params`` (free velocity control points strictly inside the bound)."""
        v = self._free_velocity(params, init_pos, init_vel)
        vmax = self.squash_vel.to(v).unsqueeze(-1)
        if (v.abs() >= vmax).any():
            raise ValueError("inverse() needs weights whose free velocity control points lie strictly inside "
                             "(1 - margin) max_vel")
        dv = vmax * torch.atanh(v / vmax) - v
        return params + (dv @ self.A_inv.to(v).T).flatten(-2)

    def log_abs_det_jacobian(self, params: Tensor, init_pos: Tensor, init_vel: Tensor) -> Tensor:
        """``log|det ∂h/∂w̃|`` ``[*B]`` at latent weights ``params``: ``Σ log sech²(v / v_max)``."""
        v = self._free_velocity(params, init_pos, init_vel)
        x = v / self.squash_vel.to(v).unsqueeze(-1)
        # log sech² x = 2 (log 2 - |x| - log(1 + e^{-2|x|})), stable for large |x|
        return (2.0 * (math.log(2.0) - x.abs() - torch.nn.functional.softplus(-2.0 * x.abs()))).sum(dim=(-1, -2))


class DecisionBounds:
    """``maps[k]``: the :class:`VelocityBound` of re-planned decision ``k``'s MP (``mps[k]`` of an
    :class:`erl.collect.replanning_env.DecisionMPs`), built once and kept. Each decision's plan is
    squashed with its own MP's velocity control points (its phase is the rest of the episode), so
    the bound holds over every interval; its first velocity control point is the start velocity the
    plan is conditioned on, inside the bound for ``condition_on="desired"`` (the previous bounded
    plan's) and for a measured velocity inside the limits."""

    def __init__(self, mps, max_vel, margin: float = 1e-3, device: torch.device | str | None = None):
        self.mps, self.max_vel, self.margin, self.device = mps, max_vel, margin, device
        self._maps: dict[int, VelocityBound] = {}

    def __getitem__(self, k: int) -> VelocityBound:
        if k not in self._maps:
            self._maps[k] = VelocityBound(self.mps[k], self.max_vel, self.margin).to(self.device)
        return self._maps[k]

