r"""KL trust-region projection layer of [1] for full-covariance Gaussians, solved in torch.

The mean is projected in closed form (see :mod:`erl.algos.projections.base`). The covariance projection

.. math::
    \tilde\Sigma = \arg\min_{\tilde\Sigma} \mathrm{KL}_\Sigma(\tilde\Sigma \,\|\, \Sigma)
    \quad \text{s.t.} \quad \mathrm{KL}_\Sigma(\tilde\Sigma \,\|\, \Sigma_o) \le \epsilon_\Sigma,
    \qquad
    \mathrm{KL}_\Sigma(A \,\|\, B) = \tfrac12\left(\mathrm{tr}(B^{-1}A) - P + \log|B| - \log|A|\right),

has, by stationarity of its Lagrangian ("KL projection", Sec. 4 and Appendix of [1]), the solution

.. math::
    \tilde\Sigma^{-1} = \frac{\eta\,\Sigma_o^{-1} + \Sigma^{-1}}{\eta + 1},

with the multiplier :math:`\eta \ge 0` that makes the constraint active. The reference
implementation finds η with a C++ solver; here it is a batched, safeguarded Newton solve in torch.

**Solve.** With :math:`a_i` the eigenvalues of the whitened covariance
:math:`\Sigma_o^{-1/2}\Sigma\Sigma_o^{-1/2}` (squared singular values of :math:`L_o^{-1}L`) and
:math:`s = 1/(1+\eta) \in (0, 1]`, the whitened :math:`\tilde\Sigma` has eigenvalues
:math:`b_i = 1/(1 + s c_i)`, :math:`c_i = 1/a_i - 1`, so the constraint is the scalar equation

.. math::
    h(s) = \tfrac12 \sum_i \left[\log(1 + s c_i) - \frac{s c_i}{1 + s c_i}\right] = \epsilon_\Sigma,
    \qquad h'(s) = \tfrac12 \sum_i \frac{s c_i^2}{(1 + s c_i)^2} \ge 0,

with :math:`h(0) = 0` and :math:`h(1) = \mathrm{KL}_\Sigma(\Sigma\|\Sigma_o) > \epsilon_\Sigma`: a
bracketed root, found by Newton steps that fall back to bisection when they leave the bracket
(float64, vectorised over the batch, ``max_iter`` iterations at most).

**Projected factor.** :math:`\tilde\Sigma = (1+\eta)\,L\,(I + \eta G)^{-1} L^T` with
:math:`G = L^T\Sigma_o^{-1}L`. Writing :math:`I + \eta G = U U^T` with :math:`U` upper triangular
(the Cholesky factor of the index-reversed matrix, reversed), :math:`\tilde L = \sqrt{1+\eta}\,L\,U^{-T}`
is lower triangular with a positive diagonal. No covariance or precision is inverted, and
:math:`I + \eta G` has all eigenvalues :math:`\ge 1`.

**Gradient.** η is a function of (L, L_o, ε) through :math:`F(\eta, L, L_o) = \mathrm{KL}_\Sigma(\tilde\Sigma(\eta)\|\Sigma_o) - \epsilon_\Sigma = 0`.
By the implicit function theorem (Appendix of [1])

.. math::
    \frac{\partial\eta}{\partial\theta} = -\left(\frac{\partial F}{\partial\eta}\right)^{-1}\frac{\partial F}{\partial\theta},
    \qquad \theta \in \{L, L_o\},

which :class:`_KLCovMultiplier` implements in closed form. F depends on L and L_o only through
the eigenvalues :math:`a_i` of :math:`M = W^T W`, :math:`W = L_o^{-1} L`, so with
:math:`\partial F/\partial\eta = -s^2 h'(s)` and
:math:`\partial F/\partial a_i = -\tfrac12 s^2 c_i / ((1 + s c_i)^2 a_i^2)`,

.. math::
    \frac{\partial\eta}{\partial a_i} = -\frac{c_i}{2 h'(s) (1 + s c_i)^2 a_i^2}, \qquad
    \bar W = 2 W Q \,\mathrm{diag}(\bar a)\, Q^T = 2k\,(W^{-T} - W)\,N^{-2}, \quad
    \bar L = L_o^{-T} \bar W, \quad \bar L_o = -L_o^{-T} \bar W W^T

with :math:`\bar a_i = \bar\eta\,\partial\eta/\partial a_i` and :math:`M = Q\,\mathrm{diag}(a)\,Q^T`
(the gradient of a spectral function, well defined for repeated eigenvalues; lower triangles kept).
Since :math:`\bar a_i = k (1 - a_i) / (a_i ((1 - s) a_i + s)^2)` with :math:`k = -\bar\eta / (2h'(s))`,
the matrix function is :math:`k (I - M) M^{-1} N^{-2}`, :math:`N = (1 - s) M + s I`, and
:math:`W M^{-1} = W^{-T}`: triangular and Cholesky solves, no eigendecomposition; the Function
returns :math:`\bar W`, and autograd of :math:`W = L_o^{-1} L` gives :math:`\bar L, \bar L_o`;
rows inside the trust region have η = 0 and zero gradient. (This is the derivative autograd would
give by differentiating F through the projected factor, without building that factor a second
time.) The projected factor is then built from η, L and W with differentiable torch ops, so the
total derivative is
:math:`\partial\tilde L/\partial\theta + \partial\tilde L/\partial\eta \cdot \partial\eta/\partial\theta`.

References:
    [1] F. Otto, P. Becker, N. A. Vien, H. C. Ziesche, G. Neumann. "Differentiable Trust Region Layers
        for Deep Reinforcement Learning." ICLR, 2021. https://openreview.net/forum?id=qYZD-AO1Vn
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from erl.algos.projections.base import BaseProjection, _kl_cov_part, mahalanobis_sq

__all__ = ["KLProjection"]


def _kl_cov_interp(scale_tril: Tensor, white: Tensor, eta: Tensor) -> Tensor:
    r"""Cholesky factor of :math:`\tilde\Sigma` with :math:`\tilde\Sigma^{-1} = (\eta\Sigma_o^{-1} + \Sigma^{-1})/(\eta+1)`.

    Args:
        scale_tril (Tensor): L, ``[*C, P, P]``.
        white (Tensor): the whitened factor :math:`A = L_o^{-1} L`, ``[*C, P, P]``.
        eta (Tensor): η ≥ 0, ``[*C]``.

    Returns:
        Tensor: :math:`\tilde L = \sqrt{1+\eta}\,L\,U^{-T}`, ``[*C, P, P]``; equals L where η = 0.
    """
    num_dim = scale_tril.shape[-1]
    eye = torch.eye(num_dim, dtype=scale_tril.dtype, device=scale_tril.device)
    gram = white.mT @ white  # G = Aᵀ A = Lᵀ Σ_o⁻¹ L
    inner = eye + eta[..., None, None] * gram  # I + η G = U Uᵀ
    chol_rev = torch.linalg.cholesky(inner.flip(-2, -1))  # J (I + η G) J = C Cᵀ, U = J C J
    # (L J) C⁻ᵀ, then · J: L J C⁻ᵀ J = L U⁻ᵀ (lower triangular)
    x = torch.linalg.solve_triangular(chol_rev.mT, scale_tril.flip(-1), upper=True, left=False)
    tril = x.flip(-1) * torch.sqrt(1.0 + eta)[..., None, None]  # Σ̃ = (1+η) L (I + η G)⁻¹ Lᵀ
    return torch.tril(tril)


@torch.no_grad()
def _solve_multiplier(white: Tensor, bound: float, max_iter: int, tol: float) -> tuple[Tensor, Tensor]:
    """``(η, a)``: η ≥ 0 per batch row with KL_Σ(Σ̃(η) ‖ Σ_o) = ε_Σ (η = 0 where already inside), and
    the eigenvalues a_i, from the whitened factor ``white = L_o⁻¹ L``; see module docstring."""
    a = torch.linalg.svdvals(white).square()  # eigenvalues of Σ_o^-1/2 Σ Σ_o^-1/2, [*C, P]
    c = 1.0 / a - 1.0
    kl_now = 0.5 * (a - 1.0 - a.log()).sum(-1)  # h(1)
    active = kl_now > bound

    def h_and_slope(s: Tensor) -> tuple[Tensor, Tensor]:
        sc = s[..., None] * c
        h = 0.5 * (torch.log1p(sc) - sc / (1.0 + sc)).sum(-1)
        slope = 0.5 * (s[..., None] * c.square() / (1.0 + sc).square()).sum(-1)
        return h - bound, slope

    lo = torch.zeros_like(kl_now)
    hi = torch.ones_like(kl_now)
    # h(s) ≈ s² Σ c² / 4 near s = 0: start from that quadratic's root
    s = torch.sqrt(4.0 * bound / c.square().sum(-1).clamp_min(torch.finfo(c.dtype).tiny)).clamp(max=1.0)
    s = torch.where(active, s, hi)
    for _ in range(max_iter):
        resid, slope = h_and_slope(s)
        done = (resid.abs() <= tol * bound) | ~active
        if bool(done.all()):
            break
        above = resid > 0
        hi = torch.where(above, s, hi)
        lo = torch.where(above, lo, s)
        newton = s - resid / slope
        inside = (newton > lo) & (newton < hi)  # False for nan
        s_next = torch.where(inside, newton, 0.5 * (lo + hi))
        s = torch.where(done, s, s_next)
    return torch.where(active, 1.0 / s - 1.0, torch.zeros_like(s)), a  # η = 1/s - 1, and the a_i


class _KLCovMultiplier(torch.autograd.Function):
    """η(W) of the KL covariance projection, ``W = L_o⁻¹ L`` (η depends on L and L_o only through it);
    backward by the implicit function theorem, in closed form (module docstring)."""

    @staticmethod
    def forward(ctx, white: Tensor, bound: float, max_iter: int, tol: float) -> Tensor:
        eta, a = _solve_multiplier(white, bound, max_iter, tol)
        ctx.save_for_backward(white, eta, a)
        return eta

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_eta: Tensor):
        white, eta, a = ctx.saved_tensors
        active = eta > 0
        s = 1.0 / (1.0 + eta)
        c = 1.0 / a - 1.0
        slope = 0.5 * (s[..., None] * c.square() / (1.0 + s[..., None] * c).square()).sum(-1)  # h'(s) > 0 if active
        k = torch.where(active, -0.5 * grad_eta / torch.where(active, slope, torch.ones_like(slope)), 0.0)
        # ā_i = k (1 - a_i) / (a_i ((1 - s) a_i + s)²), so Q diag(ā) Qᵀ = k (I - M) M⁻¹ N⁻² with
        # N = (1 - s) M + s I, and W̄ = 2 W Q diag(ā) Qᵀ = 2 k (W⁻ᵀ - W) N⁻² (W M⁻¹ = W⁻ᵀ; W is
        # lower triangular): solves instead of an eigendecomposition
        eye = torch.eye(white.shape[-1], dtype=white.dtype, device=white.device)
        n_chol = torch.linalg.cholesky((1.0 - s)[..., None, None] * (white.mT @ white) + s[..., None, None] * eye)
        x = torch.linalg.solve_triangular(white.mT, eye, upper=True) - white  # W⁻ᵀ - W
        x = torch.cholesky_solve(torch.cholesky_solve(x.mT, n_chol), n_chol).mT  # (W⁻ᵀ - W) N⁻²
        return (2.0 * k[..., None, None] * x).tril(), None, None, None  # W̄ (W is lower triangular)


def _kl_multiplier(scale_tril: Tensor, old_scale_tril: Tensor, bound: float, max_iter: int, tol: float
                   ) -> tuple[Tensor, Tensor]:
    """``(η, W)``: the multiplier of the KL covariance projection and the whitened factor ``W = L_o⁻¹ L``
    it was solved from (differentiable in L and L_o through W)."""
    white = torch.linalg.solve_triangular(old_scale_tril, scale_tril, upper=False)
    return _KLCovMultiplier.apply(white, bound, max_iter, tol), white


class KLProjection(BaseProjection):
    r"""KL trust-region projection layer ("KL projection", Sec. 4 of [1]) for full-covariance Gaussians.

    Mean part :math:`\tfrac12(\mu-\mu_o)^T\Sigma_o^{-1}(\mu-\mu_o) \le \epsilon_\mu`, projected in
    closed form; covariance part :math:`\mathrm{KL}_\Sigma(\tilde\Sigma\|\Sigma_o) \le \epsilon_\Sigma`,
    projected through the convex dual

    .. math::
        \tilde\Sigma^{-1} = \frac{\eta^*\Sigma_o^{-1} + \Sigma^{-1}}{\eta^* + 1},
        \qquad \eta^*: \ \mathrm{KL}_\Sigma(\tilde\Sigma\|\Sigma_o) = \epsilon_\Sigma,

    solved numerically per batch row in float64 and differentiated implicitly (module docstring).

    Args:
        mean_bound (float): ε_μ > 0 (nats).
        cov_bound (float): ε_Σ > 0 (nats).
        max_iter (int): maximum safeguarded Newton iterations of the η solve. Default 100.
        tol (float): stop once ``|KL_Σ - ε_Σ| <= tol * ε_Σ`` on every row. Default 1e-12.
        **kwargs: trust_region_coeff, entropy schedule, validate_args; see :class:`BaseProjection`.

    Examples:
        >>> import torch
        >>> proj = KLProjection(mean_bound=0.05, cov_bound=0.0005)
        >>> mean, tril = torch.randn(16, 4), torch.eye(4).expand(16, 4, 4) * 1.2
        >>> mean_p, tril_p = proj(mean, tril, torch.zeros(16, 4), torch.eye(4).expand(16, 4, 4))
        >>> kl_mean, kl_cov = proj.distance(mean_p, tril_p, torch.zeros(16, 4), torch.eye(4))
        >>> round(kl_cov.max().item(), 6)
        0.0005

    References:
        [1] F. Otto, P. Becker, N. A. Vien, H. C. Ziesche, G. Neumann. "Differentiable Trust Region
            Layers for Deep Reinforcement Learning." ICLR, 2021.
    """

    kind = "kl"

    def __init__(self, mean_bound: float, cov_bound: float, *, max_iter: int = 100, tol: float = 1e-12, **kwargs):
        super().__init__(mean_bound, cov_bound, **kwargs)
        if max_iter < 1:
            raise ValueError(f"max_iter must be >= 1, got {max_iter}")
        self.max_iter = int(max_iter)
        self.tol = float(tol)

    def _mean_part(self, mean: Tensor, old_mean: Tensor, old_scale_tril: Tensor) -> Tensor:
        return 0.5 * mahalanobis_sq(mean, old_mean, old_scale_tril)  # mean part of the KL

    def _cov_part(self, scale_tril: Tensor, old_scale_tril: Tensor) -> Tensor:
        return _kl_cov_part(scale_tril, old_scale_tril)

    def _project_cov(self, scale_tril: Tensor, old_scale_tril: Tensor) -> Tensor:
        eta, white = _kl_multiplier(scale_tril, old_scale_tril, self.cov_bound, self.max_iter, self.tol)
        tril = _kl_cov_interp(scale_tril, white, eta)
        return torch.where((eta > 0)[..., None, None], tril, scale_tril)
