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

Acceleration limits (``algo.max_acc``, or ``algo.bound_acc`` for the task's ``joint_acc_limits``)
bound BMP's acceleration control points ``c''_i / T²`` the same way (the acceleration profile lies
in their hull): ``penalty`` adds their squared excess, ``hard`` maps with :class:`KinodynamicBound`,
a radial bijection of the free velocity control points onto the polytope where both the velocity
and the acceleration control points are inside their bounds (a box no longer suffices, since
acceleration control points are differences of velocity ones), and runs log
``train/acc_violation_rate`` from a dense check that includes the knots.

Re-planned episodes (``algo.replan_every``): decision ``k`` plans with its own MP (the episode's MP
re-planned at ``t_k``), so :class:`DecisionBounds` holds one :class:`VelocityBound` per decision,
:func:`decision_velocity_penalty` takes each row's control points from its decision's MP, and
:func:`decision_violations` checks each decision over the interval it ran. ``hard`` then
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

from erl.episode import decision_rows, start_state_values
from mp.base import ConvexHullBounded

__all__ = ["KINODYNAMIC_MODES", "DEFAULT_KINODYNAMIC", "DEFAULT_PENALTY_SCALE", "VelocityBound", "KinodynamicBound", "make_bound", "DecisionBounds", "check_mode",
           "check_acceleration", "same_noise_weights", "velocity_penalty", "decision_velocity_penalty", "PENALTY_SCALES", "check_scale",
           "velocity_violations", "acceleration_violations", "decision_violations"]

#: ``none``: no bound; ``penalty``: the loss term above; ``hard``: :class:`VelocityBound`
KINODYNAMIC_MODES = ("none", "penalty", "hard")
#: the default mode (the losses' and ``algo.kinodynamic``'s): no bound
DEFAULT_KINODYNAMIC = KINODYNAMIC_MODES[0]


def check_mode(mode: str, mp, max_vel) -> Tensor | None:
    """Validate a kinodynamic setting; returns ``max_vel`` as a tensor (None for ``none``)."""
    if mode not in KINODYNAMIC_MODES:
        raise ValueError(f"algo.kinodynamic must be one of {list(KINODYNAMIC_MODES)}, got {mode!r}")
    if mode == DEFAULT_KINODYNAMIC:
        return None
    if not isinstance(mp, ConvexHullBounded):
        raise ValueError(f"algo.kinodynamic={mode!r} bounds BMP's velocity control points; {type(mp).__name__} "
                         "has none (its trajectories have no convex-hull bound): use mp=bmp or algo.kinodynamic=none")
    if max_vel is None:
        raise ValueError(f"algo.kinodynamic={mode!r} needs velocity limits: set algo.max_vel=[...] (one per DoF) "
                         "or use a task with joint_vel_limits")
    return _limits("algo.max_vel", max_vel, mp.num_dof)


def check_acceleration(mode: str, mp, max_acc) -> Tensor | None:
    """Validate acceleration limits (None: no acceleration bound); returns them as a tensor."""
    if max_acc is None or mode == DEFAULT_KINODYNAMIC:
        return None
    if not isinstance(mp, ConvexHullBounded) or mp.degree < 2:
        degree = f"degree-{mp.degree} " if isinstance(mp, ConvexHullBounded) else ""
        raise ValueError(f"acceleration limits bound BMP's acceleration control points, which a {degree}"
                         f"{type(mp).__name__} lacks: use a BMP of degree >= 2")
    return _limits("algo.max_acc", max_acc, mp.num_dof)


def _limits(name: str, values, num_dof: int) -> Tensor:
    limit = torch.as_tensor(values, dtype=torch.float64).flatten()
    if limit.numel() not in (1, num_dof) or not torch.isfinite(limit).all() or (limit <= 0).any():
        raise ValueError(f"{name} must be 1 or {num_dof} positive finite numbers, got {limit.tolist()}")
    return limit


def same_noise_weights(weights: Tensor, old_mean: Tensor, old_tril: Tensor, mean: Tensor, tril: Tensor) -> Tensor:
    """``μ + L L_old⁻¹ (w − μ_old)`` ``[N, P]``: the executed weights under another Gaussian, same noise."""
    eps = torch.linalg.solve_triangular(old_tril, (weights - old_mean).unsqueeze(-1), upper=False)
    return mean + (tril @ eps).squeeze(-1)


#: ``absolute``: the excess in the limits' units (rad/s, rad/s²); ``relative``: as a fraction of the limit
PENALTY_SCALES = ("absolute", "relative")
#: the default scale of the penalty (the losses' and ``algo.kinodynamic_scale``'s)
DEFAULT_PENALTY_SCALE = PENALTY_SCALES[0]


def check_scale(scale: str) -> str:
    """``scale`` if it is one of :data:`PENALTY_SCALES`, else a ``ValueError`` naming them."""
    if scale not in PENALTY_SCALES:
        raise ValueError(f"algo.kinodynamic_scale must be one of {list(PENALTY_SCALES)}, got {scale!r}")
    return scale


def velocity_penalty(mp, weights: Tensor, init_pos: Tensor, init_vel: Tensor, max_vel: Tensor,
                     max_acc: Tensor | None = None, scale: str = DEFAULT_PENALTY_SCALE) -> Tensor:
    """Mean over episodes of ``Σ_{i,d} max(|c'_{i,d}| / T − v_max,d, 0)²`` (BMP's velocity control
    points), plus ``Σ_{i,d} max(|c''_{i,d}| / T² − a_max,d, 0)²`` with acceleration limits.

    ``scale="relative"`` takes each excess as a fraction of its limit, ``max(|c'| / v_max − 1, 0)²``
    (and ``max(|c''| / a_max − 1, 0)²``): dimensionless, so the velocity and the acceleration terms
    weigh alike whatever the limits' units (in absolute terms the Panda's acceleration excesses,
    in rad/s², outweigh its velocity excesses about fifty-fold)."""
    check_scale(scale)
    bv = start_state_values(mp, init_pos.to(weights), init_vel.to(weights))
    if scale == "absolute":
        out = mp.velocity_bound_penalty(weights, max_vel.to(weights), **bv)
    else:
        vcp = mp.velocity_control_points(weights, **bv)
        out = torch.relu(vcp.abs() / max_vel.to(weights) - 1.0).square().sum(dim=(-1, -2))
    if max_acc is not None:
        acp = mp.acceleration_control_points(weights, **bv)
        excess = acp.abs() - max_acc.to(weights) if scale == "absolute" else acp.abs() / max_acc.to(weights) - 1.0
        out = out + torch.relu(excess).square().sum(dim=(-1, -2))
    return out.mean()


def decision_velocity_penalty(mps, weights: Tensor, init_pos: Tensor, init_vel: Tensor, decision: Tensor,
                              max_vel: Tensor, max_acc: Tensor | None = None,
                              scale: str = DEFAULT_PENALTY_SCALE) -> Tensor:
    """:func:`velocity_penalty` of re-planned decisions: row ``i``'s control points are those of
    decision ``decision[i]``'s MP (``mps[k]``, its own duration and start state); the mean over all rows."""
    total = weights.new_zeros(())
    for k, rows in decision_rows(decision):
        total = total + velocity_penalty(mps[k], weights[rows], init_pos[rows], init_vel[rows], max_vel,
                                         max_acc, scale) * rows.numel()
    return total / weights.shape[0]


@torch.no_grad()
def velocity_violations(mp, weights: Tensor, init_pos: Tensor, init_vel: Tensor, max_vel: Tensor,
                        times_per_second: float = 500, until: float | None = None) -> Tensor:
    """``[N]`` bool: the desired trajectory of ``weights`` exceeds ``max_vel`` somewhere, checked at
    ``times_per_second`` points per second from the MP's start to ``until`` (default its end: the
    whole episode; a re-planned decision's MP is executed only up to the next replanning point), 10×
    box pushing's control rate by default."""
    times = _check_times(mp, times_per_second, until, weights)
    vel = mp.velocity(weights, times, **start_state_values(mp, init_pos.to(weights), init_vel.to(weights)))
    return (vel.abs() > max_vel.to(weights)).flatten(1).any(-1)


@torch.no_grad()
def acceleration_violations(mp, weights: Tensor, init_pos: Tensor, init_vel: Tensor, max_acc: Tensor,
                            times_per_second: float = 500, until: float | None = None) -> Tensor:
    """``[N]`` bool: the desired acceleration exceeds ``max_acc`` somewhere, checked as
    :func:`velocity_violations` plus at the knots (a cubic B-spline's acceleration is piecewise
    linear, so its extremes are there)."""
    times = _check_times(mp, times_per_second, until, weights)
    if isinstance(mp, ConvexHullBounded):  # a B-spline's knots (phase) in seconds
        knots = mp.t0 + mp.knots.to(weights) * mp.span
        times = torch.cat([times, knots[(knots >= times[0]) & (knots <= times[-1])]]).sort().values
    acc = mp.trajectory(weights, times, **start_state_values(mp, init_pos.to(weights), init_vel.to(weights))).acc
    return (acc.abs() > max_acc.to(weights)).flatten(1).any(-1)


def _check_times(mp, times_per_second: float, until: float | None, like: Tensor) -> Tensor:
    """From the MP's start (``condition_time``: ``t0``, or where a re-planned ProDMP starts, whose
    ``t0`` stays the episode's) to ``until`` (default the MP's end)."""
    start = mp.condition_time
    end = mp.end_time if until is None else float(until)
    num = max(2, int((end - start) * times_per_second) + 1)
    return torch.linspace(start, end, num, dtype=like.dtype, device=like.device)


@torch.no_grad()
def decision_violations(check, mps, weights: Tensor, init_pos: Tensor, init_vel: Tensor, decision: Tensor,
                        limit: Tensor, interval: float, maps=None, times_per_second: float = 500) -> Tensor:
    """``check`` (:func:`velocity_violations` or :func:`acceleration_violations`) of re-planned
    decisions ``[N · K]`` (rows of :func:`erl.collect.replanning_env.decisions`): row ``i`` executed
    decision ``decision[i]``'s MP (``mps[k]``) with its weights (through ``maps[k]`` in hard mode)
    from its start state, for ``interval`` seconds, the span checked."""
    out = torch.zeros(weights.shape[0], dtype=torch.bool, device=weights.device)
    for k, rows in decision_rows(decision):
        mp, w = mps[k], weights[rows]
        if maps is not None:
            w = maps[k](w, init_pos[rows], init_vel[rows])
        out[rows] = check(mp, w, init_pos[rows], init_vel[rows], limit, times_per_second,
                          until=mp.condition_time + interval)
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
        A = mp._d1.to(torch.float64) @ coef / mp.span  # velocity control points per unit weight [n-1, W]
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
        bv = start_state_values(self.mp, init_pos.to(params), init_vel.to(params))
        vcp = self.mp.velocity_control_points(params, **bv)  # [*B, n-1, D]
        return vcp[..., self.rows.to(vcp.device), :].transpose(-1, -2)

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


class KinodynamicBound(VelocityBound):
    r"""``mode="hard"`` with acceleration limits: ``h(w̃)`` maps the free velocity control points of
    ``w̃`` into the polytope where every velocity control point is within ``v_max`` and every
    acceleration control point within ``a_max`` (acceleration control points are differences of
    velocity ones, ``c''_i = (p-1)/(u_{i+p+1} - u_{i+2}) (c'_{i+1} - c'_i)``, so the box of
    :class:`VelocityBound` no longer suffices). Per DoF, with ``K`` that polytope (less the margin)
    and ``m`` a point inside it (the velocity control points interpolated between the fixed ones),

    .. math::
        v' = m + (v - m) \frac{\tanh g(v - m)}{g(v - m)}, \qquad
        g(x) = \max_j \frac{a_j^T x}{b_j - a_j^T m}

    (``g`` the gauge of ``K - m``, positively homogeneous, ``g < 1`` exactly inside): a radial
    bijection of the free velocity control points onto the interior of ``K``, the identity to first
    order at ``m``. Like the per-coordinate squash it does not depend on the policy, so the
    likelihood ratios stay those of the latent plan, and its log-determinant is
    ``Σ_d [(W - 1) log(tanh g / g) + log sech² g]`` (homogeneity of ``g``).

    Args:
        mp, max_vel, margin: as :class:`VelocityBound`.
        max_acc: ``[D]`` or one acceleration bound for all DoFs (units/s²).

    Raises:
        ValueError: (on call) where the boundary conditions leave no plan inside both bounds from
            the interpolated point (a start velocity beyond the bound, or one that cannot reach
            the end velocity within ``a_max``).
    """

    def __init__(self, mp, max_vel, max_acc, margin: float = 1e-3):
        super().__init__(mp, max_vel, margin)
        acc = check_acceleration("hard", mp, max_acc)
        self.register_buffer("max_acc", acc.expand(mp.num_dof).clone())
        self.register_buffer("squash_acc", self.max_acc * (1.0 - margin))
        n1 = mp._d1.shape[0]  # velocity control points
        fixed = torch.tensor([i for i in range(n1) if i not in set(self.rows.tolist())], dtype=torch.long)
        d2 = mp._d2.to(torch.float64) / mp.span  # acceleration control points per velocity one [n-2, n-1]
        self.register_buffer("fixed", fixed)
        self.register_buffer("M_free", d2[:, self.rows])  # [n-2, W]
        self.register_buffer("M_fixed", d2[:, fixed])  # [n-2, F]
        # the centre: each free velocity control point interpolated (by index) between its fixed neighbours
        free = self.rows.to(torch.float64)
        if fixed.numel() == 0:
            interp = torch.zeros(free.numel(), 0, dtype=torch.float64)
        else:
            fx = fixed.to(torch.float64)
            interp = torch.zeros(free.numel(), fixed.numel(), dtype=torch.float64)
            for j, i in enumerate(free.tolist()):
                lo, hi = fx[fx < i], fx[fx > i]
                if lo.numel() and hi.numel():
                    a, b = lo.max(), hi.min()
                    t = (i - a) / (b - a)
                    interp[j, int((fx == a).nonzero())] = 1.0 - t
                    interp[j, int((fx == b).nonzero())] = t
                else:
                    interp[j, int((fx == (lo.max() if lo.numel() else hi.min())).nonzero())] = 1.0
        self.register_buffer("interp", interp)  # [W, F]: centre = interp @ fixed velocity control points

    def _parts(self, params: Tensor, init_pos: Tensor, init_vel: Tensor):
        """Free velocity control points ``v`` ``[*B, D, W]``, the centre ``m`` and the slack of every
        constraint at it: ``(v, m, up_v, lo_v, up_a, lo_a)`` (upper and lower, each positive inside)."""
        bv = start_state_values(self.mp, init_pos.to(params), init_vel.to(params))
        vcp = self.mp.velocity_control_points(params, **bv).transpose(-1, -2)  # [*B, D, n-1]
        v, vf = vcp[..., self.rows.to(vcp.device)], vcp[..., self.fixed.to(vcp.device)]  # maps may live on another device
        m = vf @ self.interp.to(v).T  # [*B, D, W]
        acc_m = m @ self.M_free.to(v).T + vf @ self.M_fixed.to(v).T  # [*B, D, n-2]
        vmax, amax = self.squash_vel.to(v).unsqueeze(-1), self.squash_acc.to(v).unsqueeze(-1)
        slack = (vmax - m, vmax + m, amax - acc_m, amax + acc_m)
        bad = torch.stack([(x <= 0).any(-1) for x in slack]).any(0)  # [*B, D]
        if bool(bad.any()):
            rows = bad.any(-1).nonzero()
            first = tuple(rows[0].tolist())
            dof = int(bad[first].nonzero()[0])
            raise ValueError(
                f"algo.kinodynamic='hard' with algo.max_acc: the boundary conditions of {len(rows)} plan(s) leave no "
                f"plan inside both bounds from the interpolated start (plan {list(first)}, DoF {dof}: start velocity "
                f"{float(init_vel[first + (dof,)]):.4g}, max_vel {float(self.max_vel[dof]):.4g}, max_acc "
                f"{float(self.max_acc[dof]):.4g} over {self.mp.span:.4g} s): a start velocity beyond max_vel, or "
                "one that cannot reach the end velocity within max_acc; loosen max_acc or start slower")
        return v, m, slack

    def _gauge(self, x: Tensor, slack) -> Tensor:
        """``g(x)`` ``[*B, D]`` of offsets ``x`` ``[*B, D, W]`` from the centre."""
        up_v, lo_v, up_a, lo_a = slack
        ax = x @ self.M_free.to(x).T
        return torch.cat([x / up_v, -x / lo_v, ax / up_a, -ax / lo_a], -1).amax(-1).clamp_min(0.0)

    @staticmethod
    def _radial(g: Tensor, inverse: bool = False) -> Tensor:
        """``tanh(g)/g`` (``atanh(g)/g`` for the inverse), 1 at ``g = 0``."""
        safe = torch.where(g > 0, g, torch.ones_like(g))
        out = (torch.atanh(safe) if inverse else torch.tanh(safe)) / safe
        return torch.where(g > 0, out, torch.ones_like(g))

    def forward(self, params: Tensor, init_pos: Tensor, init_vel: Tensor) -> Tensor:
        v, m, slack = self._parts(params, init_pos, init_vel)
        x = v - m
        v_new = m + x * self._radial(self._gauge(x, slack)).unsqueeze(-1)
        return params + ((v_new - v) @ self.A_inv.to(v).T).flatten(-2)

    def inverse(self, params: Tensor, init_pos: Tensor, init_vel: Tensor) -> Tensor:
        v, m, slack = self._parts(params, init_pos, init_vel)
        y = v - m
        g = self._gauge(y, slack)
        if (g >= 1.0).any():
            raise ValueError("inverse() needs weights whose velocity and acceleration control points lie strictly "
                             "inside (1 - margin) of the bounds")
        v_lat = m + y * self._radial(g, inverse=True).unsqueeze(-1)
        return params + ((v_lat - v) @ self.A_inv.to(v).T).flatten(-2)

    def log_abs_det_jacobian(self, params: Tensor, init_pos: Tensor, init_vel: Tensor) -> Tensor:
        v, m, slack = self._parts(params, init_pos, init_vel)
        g = self._gauge(v - m, slack)
        W = v.shape[-1]
        log_sech2 = 2.0 * (math.log(2.0) - g - torch.nn.functional.softplus(-2.0 * g))
        return ((W - 1) * torch.log(self._radial(g)) + log_sech2).sum(-1)


def make_bound(mp, max_vel, max_acc=None, margin: float = 1e-3) -> VelocityBound:
    """:class:`VelocityBound` (velocity limits), or :class:`KinodynamicBound` with acceleration limits too."""
    return VelocityBound(mp, max_vel, margin) if max_acc is None else KinodynamicBound(mp, max_vel, max_acc, margin)


class DecisionBounds:
    """``maps[k]``: the bound (:func:`make_bound`) of re-planned decision ``k``'s MP (``mps[k]`` of an
    :class:`erl.episode.DecisionMPs`), built once and kept. Each decision's plan is
    squashed with its own MP's control points (its phase is the rest of the episode), so the bound
    holds over every interval; its first velocity control point is the start velocity the plan is
    conditioned on, inside the bound for ``condition_on="desired"`` (the previous bounded plan's) and
    for a measured velocity inside the limits."""

    def __init__(self, mps, max_vel, margin: float = 1e-3, device: torch.device | str | None = None, max_acc=None):
        self.mps, self.max_vel, self.max_acc, self.margin, self.device = mps, max_vel, max_acc, margin, device
        self._maps: dict[int, VelocityBound] = {}

    def __getitem__(self, k: int) -> VelocityBound:
        if k not in self._maps:
            self._maps[k] = make_bound(self.mps[k], self.max_vel, self.max_acc, self.margin).to(self.device)
        return self._maps[k]

    def cpu(self) -> "DecisionBounds":
        """The same bounds on the CPU (a collector's workers), each map built there when first used."""
        return DecisionBounds(self.mps, self.max_vel, self.margin, "cpu", self.max_acc)
