"""Probabilistic Movement Primitive (ProMP) with a normalised RBF basis.

.. math::
    y_d(t) = y_{0,d} + \\Phi(u)^\\top w_d, \\qquad u = (t - t_0) / T \\in [0, 1],

the ProMP trajectory model of [1] (Sec. 2): :math:`\\Phi` is the normalised RBF basis (it sums to 1 at every time), and
the start offset :math:`y_{0,d}` (``start_offset=True``) is the init position, as the zero-padded
ProMP of [2] uses it.

References:
    [1] A. Paraschos, C. Daniel, J. Peters, G. Neumann. "Probabilistic Movement Primitives."
        NeurIPS 2013.
    [2] G. Li, Z. Jin, M. Volpp, F. Otto, R. Lioutikov, G. Neumann. "ProDMPs: A Unified Perspective
        on Dynamic and Probabilistic Movement Primitives." IEEE RA-L 8(4), 2023 (reference
        implementation ``mp_pytorch``: bandwidth convention, zero padding).
"""

from __future__ import annotations

import torch
from torch import Tensor

from mp._rbf import check_rbf_args, normalized_rbf, rbf_centers
from mp.base import BoundaryValues, MovementPrimitive

__all__ = ["ProMP"]


def _float_times(times: Tensor) -> Tensor:
    if torch.is_tensor(times) and not times.is_floating_point():
        return times.to(torch.get_default_dtype())
    return times


class ProMP(MovementPrimitive):
    """ProMP: a normalised-RBF trajectory model, linear in the weights.

    .. math::
        b_i(u) = \\exp\\!\\left(-\\tfrac{h}{2}(u - c_i)^2\\right), \\quad
        \\phi_i(u) = \\frac{b_i(u)}{\\sum_j b_j(u)}, \\quad
        h = \\frac{\\text{width\\_factor}}{\\Delta c^2}

    (the normalised Gaussian basis of [1]). The :math:`N_z + N` centers :math:`c_i` are equally spaced by :math:`\\Delta c`
    over the phase interval [0, 1], extended by ``num_basis_outside`` centers on each side (the
    ``mp_pytorch`` convention, so ``width_factor`` is its ``basis_bandwidth_factor``: a Gaussian of
    standard deviation :math:`\\Delta c / \\sqrt{\\text{width\\_factor}}`). With ``zero_start`` =
    :math:`N_z > 0` the first :math:`N_z` basis functions get weight 0 and are not learned, so with
    ``start_offset`` the trajectory starts (approximately) at ``init_pos``. Time derivatives are
    analytic (quotient rule), divided by :math:`T` and :math:`T^2`.

    Args:
        num_dof: number of degrees of freedom ``D``.
        num_basis: learned RBF weights per DoF ``N`` (= ``num_weights``).
        duration: ``T`` in s.
        width_factor: bandwidth factor (> 0); larger gives narrower basis functions.
        num_basis_outside: centers placed outside [0, 1] on each side.
        zero_start: number :math:`N_z` of leading basis functions whose weights are fixed to 0.
        start_offset: add ``init_pos`` ``[*B, D]`` as a constant offset (then it is required).
        t0: start time in s.
        clamp_times: clamp times outside ``[t0, t0 + T]`` instead of raising.

    Examples:
        >>> mp = ProMP(num_dof=2, num_basis=5, duration=1.0)
        >>> times = torch.linspace(0, 1, 50)
        >>> traj = mp.trajectory(torch.zeros(3, mp.num_params), times, init_pos=torch.ones(3, 2))
        >>> traj.pos.shape
        torch.Size([3, 50, 2])

    References:
        [1] A. Paraschos, C. Daniel, J. Peters, G. Neumann. "Probabilistic Movement Primitives."
            NeurIPS 2013.
    """

    def __init__(
        self,
        num_dof: int,
        num_basis: int,
        duration: float,
        width_factor: float = 3.0,
        num_basis_outside: int = 0,
        zero_start: int = 0,
        start_offset: bool = True,
        t0: float = 0.0,
        clamp_times: bool = False,
    ):
        super().__init__(num_dof, duration, t0=t0, clamp_times=clamp_times)
        if not isinstance(zero_start, int) or isinstance(zero_start, bool) or zero_start < 0:
            raise ValueError(f"zero_start must be an int >= 0 (number of zero-weight leading basis), got {zero_start!r}")
        if not isinstance(num_basis, int) or isinstance(num_basis, bool) or num_basis < 1:
            raise ValueError(f"num_basis must be an int >= 1, got {num_basis!r}")
        check_rbf_args(num_basis + zero_start, width_factor, num_basis_outside)
        self.num_basis = num_basis
        self.width_factor = float(width_factor)
        self.num_basis_outside = num_basis_outside
        self.zero_start = zero_start
        self.start_offset = bool(start_offset)
        self.required_values = ("init_pos",) if self.start_offset else ()
        # c_i over the phase [0, 1] and h = width_factor / Δc², [N_z + N] (float64, CPU)
        self._centers, spacing = rbf_centers(num_basis + zero_start, num_basis_outside)
        self._bandwidth = torch.full_like(self._centers, self.width_factor / spacing**2)

    @property
    def num_weights(self) -> int:
        """Learned weights per DoF: ``num_basis``."""
        return self.num_basis

    def basis(self, times: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Normalised RBF basis and its analytic time derivatives at ``times``.

        Args:
            times: ``[T]`` or ``[*B, T]`` in s, within ``[t0, t0 + duration]``.

        Returns:
            ``(phi, dphi, ddphi)``, each ``[*B, T, num_basis]``: value (sums to 1 when
            ``zero_start == 0``), first and second time derivative (1/s, 1/s²).
        """
        u = self.phase(_float_times(times))  # u = (t - t0) / T, [*B, T]
        centers = self._centers.to(dtype=u.dtype, device=u.device)
        bandwidth = self._bandwidth.to(dtype=u.dtype, device=u.device)
        phi, dphi, ddphi = normalized_rbf(u, centers, bandwidth)  # normalised RBF [1], [*B, T, N_z + N]
        k = self.zero_start  # zero-padded weights: drop their columns
        return phi[..., k:], dphi[..., k:] / self.duration, ddphi[..., k:] / self.duration**2

    def offset(self, times: Tensor, values: BoundaryValues) -> tuple[Tensor, Tensor, Tensor]:
        """Constant offset ``init_pos`` (``start_offset=True``) or zero, each ``[*B, T, D]``.

        The results are broadcast views (read-only): materialising three constant
        ``[*B, T, D]`` tensors cost more than the mean itself.

        Args:
            times: ``[T]`` or ``[*B, T]`` in s.
            values: boundary values; only ``init_pos`` ``[*B, D]`` is used.
        """
        times = _float_times(times)
        self.check_times(times)
        num_times = times.shape[-1]
        if self.start_offset:
            if values.init_pos is None:
                raise ValueError(f"ProMP with start_offset=True needs init_pos=[*B, {self.num_dof}]")
            y0 = values.init_pos
            try:
                batch = torch.broadcast_shapes(times.shape[:-1], y0.shape[:-1])
            except RuntimeError as err:
                raise ValueError(
                    f"batch shapes do not broadcast: times {tuple(times.shape)}, init_pos {tuple(y0.shape)}"
                ) from err
            shape = (*batch, num_times, self.num_dof)
            zero = torch.zeros((), dtype=y0.dtype, device=y0.device).expand(shape)
            return y0.unsqueeze(-2).expand(shape), zero, zero
        shape = (*times.shape[:-1], num_times, self.num_dof)
        zero = torch.zeros((), dtype=times.dtype, device=times.device).expand(shape)
        return zero, zero, zero

    def extra_repr(self) -> str:
        return (
            f"{super().extra_repr()}, width_factor={self.width_factor}, num_basis_outside={self.num_basis_outside}, "
            f"zero_start={self.zero_start}, start_offset={self.start_offset}"
        )
