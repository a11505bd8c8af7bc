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

which :class:`_KLCovMultiplier` implements in its backward (the partials of F by autograd at the
converged η); rows inside the trust region have η = 0 and zero gradient. The projected factor is then
built from η, L and L_o with differentiable torch ops, so the total derivative is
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


def _kl_cov_interp(scale_tril: Tensor, old_scale_tril: Tensor, eta: Tensor) -> Tensor:
    r"""Cholesky factor of :math:`\tilde\Sigma` with :math:`\tilde\Sigma^{-1} = (\eta\Sigma_o^{-1} + \Sigma^{-1})/(\eta+1)`.

    Args:
        scale_tril (Tensor): L, ``[*C, P, P]``.
        old_scale_tril (Tensor): L_o, ``[*C, P, P]``.
        eta (Tensor): η ≥ 0, ``[*C]``.

    Returns:
        Tensor: :math:`\tilde L = \sqrt{1+\eta}\,L\,U^{-T}`, ``[*C, P, P]``; equals L where η = 0.
    """
    num_dim = scale_tril.shape[-1]
    eye = torch.eye(num_dim, dtype=scale_tril.dtype, device=scale_tril.device)
    white = torch.linalg.solve_triangular(old_scale_tril, scale_tril, upper=False)  # A = L_o⁻¹ L
    gram = white.mT @ white  # G = Aᵀ A = Lᵀ Σ_o⁻¹ L
    inner = eye + eta[..., None, None] * gram  # I + η G = U Uᵀ
    chol_rev = torch.linalg.cholesky(inner.flip(-2, -1))  # J (I + η G) J = C Cᵀ, U = J C J
    # (L J) C⁻ᵀ, then · J: L J C⁻ᵀ J = L U⁻ᵀ (lower triangular)
    x = torch.linalg.solve_triangular(chol_rev.mT, scale_tril.flip(-1), upper=True, left=False)
    tril = x.flip(-1) * torch.sqrt(1.0 + eta)[..., None, None]  # Σ̃ = (1+η) L (I + η G)⁻¹ Lᵀ
    return torch.tril(tril)


@torch.no_grad()
def _solve_multiplier(
    scale_tril: Tensor, old_scale_tril: Tensor, bound: float, max_iter: int, tol: float
) -> Tensor:
    """η ≥ 0 per batch row with KL_Σ(Σ̃(η) ‖ Σ_o) = ε_Σ (η = 0 where already inside); see module docstring."""
    white = torch.linalg.solve_triangular(old_scale_tril, scale_tril, upper=False)  # L_o⁻¹ L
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
    return torch.where(active, 1.0 / s - 1.0, torch.zeros_like(s))  # η = 1/s - 1


class _KLCovMultiplier(torch.autograd.Function):
    """η(L, L_o) of the KL covariance projection; backward by the implicit function theorem."""

    @staticmethod
    def forward(ctx, scale_tril: Tensor, old_scale_tril: Tensor, bound: float, max_iter: int, tol: float) -> Tensor:
        eta = _solve_multiplier(scale_tril, old_scale_tril, bound, max_iter, tol)
        ctx.save_for_backward(scale_tril, old_scale_tril, eta)
        return eta

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_eta: Tensor):
        scale_tril, old_scale_tril, eta = ctx.saved_tensors
        need_l, need_lo = ctx.needs_input_grad[:2]
        if not (need_l or need_lo):
            return None, None, None, None, None
        active = eta > 0
        with torch.enable_grad():
            eta_ = eta.detach().requires_grad_(True)
            l_ = scale_tril.detach().requires_grad_(need_l)
            lo_ = old_scale_tril.detach().requires_grad_(need_lo)
            residual = _kl_cov_part(_kl_cov_interp(l_, lo_, eta_), lo_)  # F + ε_Σ, rows independent
            wrt = [eta_] + [x for x, need in ((l_, need_l), (lo_, need_lo)) if need]
            grads = list(torch.autograd.grad(residual.sum(), wrt))
        d_eta = grads.pop(0)  # ∂F/∂η < 0 on active rows
        # dη/dθ = -(∂F/∂η)⁻¹ ∂F/∂θ, implicit function theorem (Appendix [1]); 0 on inactive rows
        weight = torch.where(active, -grad_eta / torch.where(active, d_eta, -torch.ones_like(d_eta)), 0.0)
        grad_l = weight[..., None, None] * grads.pop(0) if need_l else None
        grad_lo = weight[..., None, None] * grads.pop(0) if need_lo else None
        return grad_l, grad_lo, None, None, None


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
        eta = _KLCovMultiplier.apply(scale_tril, old_scale_tril, self.cov_bound, self.max_iter, self.tol)
        tril = _kl_cov_interp(scale_tril, old_scale_tril, eta)
        return torch.where((eta > 0)[..., None, None], tril, scale_tril)
