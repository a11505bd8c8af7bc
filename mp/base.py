"""The shared interface of all movement primitives: a linear model in the weights.

Every MP of this package writes the position of DoF ``d`` at time ``t`` as

.. math::
    y_d(t) = \\Psi(t)^\\top w_d + b_d(t),

where :math:`\\Psi(t) \\in \\mathbb{R}^{W}` is the MP's basis over its *learned* weights
(free control points for BMP, RBF weights for ProMP, forcing weights and goal for
ProDMP), already folded with the boundary conditions, and :math:`b_d(t)` is the offset
that the boundary values (start position/velocity, end velocity, a given goal) induce.
Velocity and acceleration follow from the analytic time derivatives of both.

Parameter layout is DoF-major: ``params[..., d * W + k]`` is weight ``k`` of DoF ``d``.
Trajectories are ``[*B, T, D]``; flattened trajectories are DoF-major like the weights
(``pos.transpose(-1, -2).reshape(*B, D * T)``), so time is the fastest index.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, fields
from typing import Any, Protocol, runtime_checkable

import torch
from torch import Tensor

__all__ = ["BoundaryValues", "ConvexHullBounded", "MovementPrimitive", "NonFiniteError", "Trajectory", "check_finite",
           "shared_factor", "unexpand"]


@dataclass(frozen=True)
class Trajectory:
    """Position, velocity and acceleration of a batch of trajectories, each ``[*B, T, D]``.

    Units are those of the demonstration (m or rad) per second and second squared.
    """

    pos: Tensor
    vel: Tensor
    acc: Tensor

    def __getitem__(self, index) -> "Trajectory":
        return Trajectory(self.pos[index], self.vel[index], self.acc[index])


@dataclass(frozen=True)
class BoundaryValues:
    """Boundary values of a batch of trajectories, each ``[*B, D]`` or ``None``.

    ``init_vel`` and ``end_vel`` are time derivatives (units/s). ``goal`` is a given
    goal position for MPs that can take one instead of learning it.
    """

    init_pos: Tensor | None = None
    init_vel: Tensor | None = None
    end_pos: Tensor | None = None
    end_vel: Tensor | None = None
    goal: Tensor | None = None

    def items(self):
        return [(f.name, getattr(self, f.name)) for f in fields(self) if getattr(self, f.name) is not None]


def unexpand(x: Tensor, event_dims: int) -> Tensor:
    """``x`` with every batch dim of stride 0 (an ``expand``ed dim, all entries one value)
    narrowed to size 1: a view holding each distinct value once, which broadcasts back to
    ``x``'s shape. Where ``x`` is ``base.expand(...)``, the result is ``base`` itself (reshaped),
    so that gradients flow to it directly; otherwise ``expand``'s backward sums over the dim."""
    out = x
    for dim in range(x.dim() - event_dims):
        if x.shape[dim] > 1 and x.stride(dim) == 0:
            out = out.narrow(dim, 0, 1)
    if out is x:
        return x
    base = x._base
    if (x.requires_grad and base is not None and out.data_ptr() == base.data_ptr()
            and _layout(out) == _layout(base)):
        # x is its base broadcast (``base.expand(...)``): the base itself, reshaped, is the same values
        # with a direct gradient path; narrowing x would make its backward fill a tensor of x's full
        # size with zeros and sum it again, a cost that grows with the batch
        return base.view(out.shape)
    return out


def shared_factor(x: Tensor) -> Tensor | None:
    """The one ``[1, ..., P, P]`` matrix a batch of factors ``x`` is an expanded view of (:func:`unexpand`
    with every batch dim narrowed to 1), or None where the batch holds several."""
    one = unexpand(x, 2)
    return one if one.shape[:-2].numel() == 1 else None


def _layout(x: Tensor) -> list[tuple[int, int]]:
    """Sizes and strides of ``x``'s dims of size > 1: equal for two tensors that are one memory
    reshaped by size-1 dims."""
    return [(n, s) for n, s in zip(x.shape, x.stride()) if n != 1]


FLOAT_DTYPES = (torch.float32, torch.float64)


def check_float_tensor(name: str, value: Any) -> None:
    """Raise a ValueError unless ``value`` is a float32 or float64 tensor (the MPs' dtypes)."""
    if not torch.is_tensor(value):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(value).__name__}")
    if value.dtype not in FLOAT_DTYPES:
        raise ValueError(f"{name} must be a float32 or float64 tensor, got {value.dtype}; "
                         "convert it with .float() or .double()")


def check_same_dtype(**tensors: Tensor | None) -> None:
    """Raise a ValueError naming the inputs when float tensors mix float32 and float64."""
    dtypes = {k: v.dtype for k, v in tensors.items() if v is not None}
    if len(set(dtypes.values())) > 1:
        listed = ", ".join(f"{k} {str(d).replace('torch.', '')}" for k, d in dtypes.items())
        raise ValueError(f"inputs mix dtypes ({listed}); pass them all as float32 or all as float64")


@runtime_checkable
class ConvexHullBounded(Protocol):
    """An MP whose position, velocity and acceleration are B-splines of degree ``p``, ``p - 1`` and
    ``p - 2`` on ``knots`` (phase, over ``span`` s from ``t0``): each derivative lies in the convex hull
    of its control points, so bounding those bounds it (Liao et al. 2024, BMP, Sec. IV-C). What
    ``algo.kinodynamic`` needs; :class:`mp.bmp.BMP` is one."""

    degree: int
    knots: Tensor
    span: float
    t0: float

    def velocity_control_points(self, params: Tensor, **values: Tensor | None) -> Tensor:
        """``[..., n - 1, D]`` in time units (rad/s)."""
        ...

    def acceleration_control_points(self, params: Tensor, **values: Tensor | None) -> Tensor:
        """``[..., n - 2, D]`` in time units (rad/s²); needs ``degree >= 2``."""
        ...


class NonFiniteError(ValueError, FloatingPointError):
    """A tensor or number holds NaN or inf; the message names it (a ValueError for bad input, a
    FloatingPointError for a training run that diverged)."""


def check_finite(name: str, value: Tensor | float, hint: str = "all inputs must be finite") -> None:
    """Raise :class:`NonFiniteError` naming ``name`` if ``value`` holds NaN or inf.

    Args:
        name: what the value is (``"params"``, ``"loss/policy"``, ``"batch/reward"``).
        value: a tensor or a number.
        hint: what to do about it, appended to the message.
    """
    value = torch.as_tensor(value)
    # NaN and inf propagate through a sum, so a finite sum proves every entry finite in one
    # reduction, without isfinite()'s boolean tensor of the input's size; only a non-finite
    # sum (bad input, or finite values that overflow) pays for the exact check
    if value.is_floating_point() and value.numel() and torch.isfinite(value.detach().sum()):
        return
    if not torch.isfinite(value).all():
        bad = int((~torch.isfinite(value)).sum())
        raise NonFiniteError(f"{name} contains {bad} NaN/inf value(s) of {value.numel()}; {hint}")


class MovementPrimitive(ABC):
    """Base class: a batched, differentiable, linear-in-the-weights trajectory generator.

    Subclasses implement :meth:`basis` (the basis over learned weights and its first two
    time derivatives) and :meth:`offset` (the part fixed by boundary values). Everything
    else (trajectories, the Gaussian trajectory distribution, regression) is shared.

    Args:
        num_dof: number of degrees of freedom ``D``.
        duration: ``T`` in s, the length of the trajectory.
        t0: start time in s; valid times are ``[t0, t0 + duration]``.
        clamp_times: clamp times outside the interval instead of raising.
    """

    #: names of the boundary values this MP needs in :meth:`offset`
    required_values: tuple[str, ...] = ()

    def __init__(self, num_dof: int, duration: float, t0: float = 0.0, clamp_times: bool = False):
        if isinstance(num_dof, bool) or not isinstance(num_dof, int) or num_dof < 1:
            raise ValueError(f"num_dof must be a positive int, got {num_dof!r}")
        if isinstance(duration, bool) or not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
            raise ValueError(f"duration must be a positive finite number of seconds, got {duration!r}")
        if isinstance(t0, bool) or not (isinstance(t0, (int, float)) and math.isfinite(t0)):
            raise ValueError(f"t0 must be a finite number of seconds, got {t0!r}")
        if not isinstance(clamp_times, bool):
            raise ValueError(f"clamp_times must be True or False, got {clamp_times!r}")
        self.num_dof = num_dof
        self.duration = float(duration)
        self.t0 = float(t0)
        self.clamp_times = clamp_times

    # ------------------------------------------------------------------ contract
    @property
    @abstractmethod
    def num_weights(self) -> int:
        """Learned weights per DoF ``W``."""

    @abstractmethod
    def basis(self, times: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Basis over the learned weights at ``times`` ``[*B, T]`` (s).

        Returns:
            ``(psi, dpsi, ddpsi)``, each ``[*B, T, W]``: value, first and second time
            derivative (1/s, 1/s²).
        """

    @abstractmethod
    def offset(self, times: Tensor, values: BoundaryValues) -> tuple[Tensor, Tensor, Tensor]:
        """Offset ``b(t)`` and its time derivatives, each ``[*B, T, D]``, from boundary values."""

    # ------------------------------------------------------------------ helpers
    @property
    def num_params(self) -> int:
        """Total learned parameters ``D * W`` (DoF-major layout)."""
        return self.num_dof * self.num_weights

    def split_params(self, params: Tensor) -> Tensor:
        """``[*B, D * W]`` → ``[*B, D, W]`` (DoF-major)."""
        self._check_last_dim("params", params, self.num_params)
        return params.reshape(*params.shape[:-1], self.num_dof, self.num_weights)

    def join_params(self, weights: Tensor) -> Tensor:
        """``[*B, D, W]`` → ``[*B, D * W]`` (DoF-major)."""
        if weights.shape[-2:] != (self.num_dof, self.num_weights):
            raise ValueError(
                f"weights must have shape [*B, {self.num_dof}, {self.num_weights}], got {tuple(weights.shape)}"
            )
        return weights.reshape(*weights.shape[:-2], self.num_params)

    def phase(self, times: Tensor) -> Tensor:
        """Phase ``u = (t - t0) / T`` in [0, 1], after validating ``times``."""
        return (self.check_times(times) - self.t0) / self.duration

    def check_times(self, times: Tensor) -> Tensor:
        """Validate that ``times`` lie in ``[t0, t0 + T]`` (or clamp when asked)."""
        check_float_tensor("times", times)
        if times.dim() < 1:
            raise ValueError("times must have shape [*B, T], got a scalar")
        check_finite("times", times)
        lo, hi = self.condition_time, self.t0 + self.duration
        tol = 1e-6 * max(1.0, abs(hi))
        if self.clamp_times:
            return times.clamp(lo, hi)
        if (times < lo - tol).any() or (times > hi + tol).any():
            what = "[t0, t0 + duration]" if lo == self.t0 else "[condition_time, t0 + duration]"
            raise ValueError(
                f"times must lie in {what} = [{lo}, {hi}] s, got values in "
                f"[{times.min().item():.6g}, {times.max().item():.6g}]; pass clamp_times=True to clamp"
            )
        return times.clamp(lo, hi)

    # ------------------------------------------------------------------ replanning
    @property
    def condition_time(self) -> float:
        """Time (s) of the initial conditions ``init_pos`` / ``init_vel``: ``t0``, or the time an MP
        from :meth:`replanned` was re-planned at. Valid times are ``[condition_time, t0 + T]``."""
        return self.t0

    @property
    def end_time(self) -> float:
        """``t0 + T`` (s), the end of the valid times."""
        return self.t0 + self.duration

    def replanned(self, at: float) -> "MovementPrimitive":
        """This MP re-planned at time ``at`` (s): an MP with the same weights' layout, valid on
        ``[at, t0 + T]``, whose trajectories meet ``init_pos`` and ``init_vel`` (the state at ``at``)
        exactly, so that a plan from the measured (or the previously desired) state continues it with
        position and velocity continuity. MPs that cannot meet boundary conditions raise."""
        raise ValueError(
            f"{type(self).__name__} cannot meet boundary conditions, so it cannot re-plan with position and "
            "velocity continuity; use BMP (start='pos+vel') or ProDMP"
        )

    def _check_replan_time(self, at: float) -> float:
        if isinstance(at, bool) or not (isinstance(at, (int, float)) and math.isfinite(at)):
            raise ValueError(f"the replanning time must be a finite number of seconds, got {at!r}")
        lo, hi = self.condition_time, self.end_time
        tol = 1e-9 * max(1.0, abs(hi))
        if not lo - tol <= at < hi - tol:
            raise ValueError(f"the replanning time must lie in [{lo}, {hi}) s (condition time to end), got {at!r}")
        return float(max(at, lo))

    def boundary_values(self, **values: Tensor | None) -> BoundaryValues:
        """Build and validate :class:`BoundaryValues` (``[*B, D]`` each) for this MP."""
        bv = BoundaryValues(**values)
        for name in self.required_values:
            if getattr(bv, name) is None:
                raise ValueError(
                    f"{type(self).__name__} with its boundary conditions needs {name}=[*B, {self.num_dof}]; "
                    f"required: {list(self.required_values)}"
                )
        for name, value in bv.items():
            check_float_tensor(name, value)
            self._check_last_dim(name, value, self.num_dof)
            check_finite(name, value)
        return bv

    def _check_last_dim(self, name: str, value: Tensor, size: int) -> None:
        if value.dim() < 1 or value.shape[-1] != size:
            raise ValueError(f"{name} must have shape [*B, {size}], got {tuple(value.shape)}")

    # ------------------------------------------------------------------ shared API
    def trajectory(
        self,
        params: Tensor,
        times: Tensor,
        **values: Tensor | None,
    ) -> Trajectory:
        """Trajectory for weights ``params`` ``[*B, D * W]`` at ``times`` ``[T]`` or ``[*B, T]``.

        Keyword arguments are boundary values (``init_pos``, ``init_vel``, ``end_pos``,
        ``end_vel``, ``goal``), each ``[*B, D]``.

        Returns:
            :class:`Trajectory` with ``pos``, ``vel``, ``acc`` of shape ``[*B, T, D]``.
        """
        return Trajectory(*self._evaluate(params, times, values, ("pos", "vel", "acc")))

    def velocity(self, params: Tensor, times: Tensor, **values: Tensor | None) -> Tensor:
        """Only the velocity ``ẏ(t) = Φ̇(t)ᵀ w + ḋ(t)``, ``[*B, T, D]``: what ``trajectory(...).vel``
        gives, without the position and acceleration products (a third of the work)."""
        return self._evaluate(params, times, values, ("vel",))[0]

    def _evaluate(self, params: Tensor, times: Tensor, values: dict, which: tuple[str, ...]) -> list[Tensor]:
        """The derivatives ``which`` (of ``pos``, ``vel``, ``acc``) of the trajectories of ``params``."""
        check_float_tensor("params", params)
        self._check_last_dim("params", params, self.num_params)
        check_finite("params", params)
        bv = self.boundary_values(**values)
        check_float_tensor("times", times)
        check_same_dtype(params=params, times=times, **dict(bv.items()))
        bases = dict(zip(("pos", "vel", "acc"), self.basis(times)))
        offsets = dict(zip(("pos", "vel", "acc"), self.offset(times, bv)))
        w = self.split_params(params)  # [*B, D, W]
        out = []
        for name in which:
            try:
                value = torch.einsum("...tk,...dk->...td", bases[name], w) + offsets[name]
            except RuntimeError as err:
                raise ValueError(
                    f"batch shapes do not broadcast: params {tuple(params.shape)}, times {tuple(times.shape)}, "
                    + ", ".join(f"{k} {tuple(v.shape)}" for k, v in bv.items())
                ) from err
            if not torch.isfinite(value.detach().sum()) and not torch.isfinite(value).all():
                raise ValueError(
                    f"the trajectory's {name} overflows {value.dtype} (|params| up to "
                    f"{params.abs().max().item():.3g}); use smaller weights"
                    + (" or float64" if value.dtype == torch.float32 else "")
                )
            out.append(value)
        return out

    def distribution(
        self,
        mean: Tensor,
        scale_tril: Tensor,
        times: Tensor,
        noise_std: float = 1e-4,
        validate_args: bool = True,
        **values: Tensor | None,
    ):
        """Gaussian over trajectories from the weight Gaussian ``N(mean, scale_tril scale_trilᵀ)``.

        Args:
            mean: ``[*B, D * W]`` weight mean (DoF-major).
            scale_tril: ``[*B, D * W, D * W]`` lower-triangular Cholesky factor with a
                positive diagonal (full covariance across DoFs).
            times: ``[T]`` or ``[*B, T]`` in s.
            noise_std: observation noise σ added as σ²I to trajectory covariances.
            validate_args: check ``mean`` and ``scale_tril`` values (off in hot loops).
            **values: boundary values as in :meth:`trajectory`.

        Returns:
            :class:`mp.distribution.TrajectoryDistribution`.
        """
        from mp.distribution import TrajectoryDistribution

        return TrajectoryDistribution(
            self, mean, scale_tril, times, noise_std=noise_std, validate_args=validate_args, **values
        )

    def fit(
        self,
        times: Tensor,
        pos: Tensor,
        vel: Tensor | None = None,
        ridge: float = 1e-10,
        **values: Tensor | None,
    ) -> Tensor:
        """Ridge regression of weights to demonstrations ``pos`` ``[*B, T, D]`` at ``times``.

        Boundary values not given are taken from the demonstration: ``init_pos`` /
        ``end_pos`` from its first / last sample, ``init_vel`` / ``end_vel`` from ``vel``
        (or a one-sided finite difference of ``pos`` when ``vel`` is None). Solves
        ``w_d = (ΨᵀΨ + λ tr(ΨᵀΨ)/W · I)⁻¹ Ψᵀ (y_d - b_d)`` per DoF (``ridge`` = λ, relative).

        Returns:
            ``[*B, D * W]`` weights (DoF-major).
        """
        check_float_tensor("times", times)
        check_float_tensor("pos", pos)
        if vel is not None:
            check_float_tensor("vel", vel)
        check_same_dtype(times=times, pos=pos, vel=vel)
        check_finite("pos", pos)
        if pos.dim() < 2 or pos.shape[-1] != self.num_dof:
            raise ValueError(f"pos must have shape [*B, T, {self.num_dof}], got {tuple(pos.shape)}")
        if pos.shape[-2] < 2:
            raise ValueError(f"fit needs at least 2 time points, got pos of shape {tuple(pos.shape)}")
        if isinstance(ridge, bool) or not (isinstance(ridge, (int, float)) and math.isfinite(ridge) and ridge >= 0):
            raise ValueError(f"ridge must be a finite number >= 0, got {ridge!r}")
        if times.dim() == 1 and times.shape[0] != pos.shape[-2]:
            raise ValueError(f"times has {times.shape[0]} points but pos has {pos.shape[-2]} (dim -2)")
        if vel is None:
            tt = times if times.dim() > 1 else times.expand(pos.shape[:-1])
            dt0 = (tt[..., 1] - tt[..., 0]).unsqueeze(-1)
            dt1 = (tt[..., -1] - tt[..., -2]).unsqueeze(-1)
            v0 = (pos[..., 1, :] - pos[..., 0, :]) / dt0
            v1 = (pos[..., -1, :] - pos[..., -2, :]) / dt1
        else:
            if vel.shape != pos.shape:
                raise ValueError(f"vel must have the shape of pos {tuple(pos.shape)}, got {tuple(vel.shape)}")
            v0, v1 = vel[..., 0, :], vel[..., -1, :]
        defaults = {"init_pos": pos[..., 0, :], "init_vel": v0, "end_pos": pos[..., -1, :], "end_vel": v1}
        for key in self.required_values:
            if values.get(key) is None and key in defaults:
                values[key] = defaults[key]
        bv = self.boundary_values(**values)
        psi, _, _ = self.basis(times)
        off, _, _ = self.offset(times, bv)
        target = pos - off  # [*B, T, D]
        gram = psi.transpose(-1, -2) @ psi  # [*B, W, W]
        eye = torch.eye(self.num_weights, dtype=psi.dtype, device=psi.device)
        # ridge relative to the mean eigenvalue, so it means the same for every basis scale
        scale = torch.diagonal(gram, dim1=-2, dim2=-1).mean(-1)[..., None, None]
        rhs = psi.transpose(-1, -2) @ target  # [*B, W, D]
        w = torch.linalg.solve(gram + ridge * scale * eye, rhs)  # [*B, W, D]
        return self.join_params(w.transpose(-1, -2))

    def extra_repr(self) -> str:
        return f"num_dof={self.num_dof}, num_weights={self.num_weights}, duration={self.duration}"

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.extra_repr()})"


