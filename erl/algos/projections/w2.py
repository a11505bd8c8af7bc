r"""Wasserstein (W2) trust-region projection layer of [1], commuting-covariance / matrix-square-root form.

For Gaussians with commuting covariances the squared W2 distance splits into
:math:`\|\mu - \mu_o\|^2 + \|S - S_o\|_F^2` with the symmetric matrix square roots
:math:`S = \Sigma^{1/2}`, :math:`S_o = \Sigma_o^{1/2}`. Scaled by the old precision
(``scale_prec=True``, the default of [1] and its reference implementation) the parts are

.. math::
    d_{\mathrm{mean}} = (\mu-\mu_o)^T\Sigma_o^{-1}(\mu-\mu_o), \qquad
    d_{\mathrm{cov}} = \mathrm{tr}\!\left(I + S_o^{-1}\Sigma S_o^{-1} - 2 S_o^{-1} S\right)
                     = \|S_o^{-1}(S - S_o)\|_F^2,

(the second equality holds for any symmetric S, S_o), and unscaled :math:`\|\mu-\mu_o\|^2`,
:math:`\|S - S_o\|_F^2`. Both covariance parts are quadratic in :math:`S - S_o`, so the projection
("Wasserstein projection", Sec. 4 of [1]) interpolates the square roots in closed form:

.. math::
    \tilde S = \frac{S + \eta S_o}{1 + \eta}, \qquad \eta = \sqrt{d_{\mathrm{cov}} / \epsilon_\Sigma} - 1,

and :math:`\tilde L = \mathrm{chol}(\tilde S^2)`. The policy here is parametrised by Cholesky
factors, so :math:`S = (LL^T)^{1/2}` is computed by an eigendecomposition whose backward solves the
Sylvester equation :math:`S\,X + X\,S = G` (:class:`_SymSqrtm`); that gradient stays finite for
repeated eigenvalues (e.g. isotropic covariances), unlike differentiating ``eigh`` directly.

References:
    [1] F. Otto, P. Becker, N. A. Vien, H. C. Ziesche, G. Neumann. "Differentiable Trust Region Layers
        for Deep Reinforcement Learning." ICLR, 2021. https://openreview.net/forum?id=qYZD-AO1Vn
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from erl.algos.projections.base import PrecisionScaledProjection

__all__ = ["W2Projection"]


class _SymSqrtm(torch.autograd.Function):
    r"""Principal square root of a symmetric positive-definite matrix, ``[*C, P, P] -> [*C, P, P]``.

    Forward: :math:`\Sigma = V\Lambda V^T`, :math:`S = V\Lambda^{1/2}V^T`. Backward (for symmetric
    perturbations, the only ones a covariance :math:`LL^T` produces): the Fréchet derivative of the
    square root solves :math:`S\,dS + dS\,S = d\Sigma`, so in the eigenbasis
    :math:`\bar\Sigma = V\,[(V^T \bar S_{\mathrm{sym}} V)_{ij} / (\sqrt{\lambda_i} + \sqrt{\lambda_j})]\,V^T`.
    """

    @staticmethod
    def forward(ctx, cov: Tensor) -> Tensor:
        evals, evecs = torch.linalg.eigh(cov)
        root = evals.clamp_min(torch.finfo(cov.dtype).tiny).sqrt()
        ctx.save_for_backward(evecs, root)
        return (evecs * root[..., None, :]) @ evecs.mT

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: Tensor) -> Tensor:
        evecs, root = ctx.saved_tensors
        grad_sym = 0.5 * (grad + grad.mT)
        inner = evecs.mT @ grad_sym @ evecs
        inner = inner / (root[..., :, None] + root[..., None, :])  # Sylvester solve in the eigenbasis
        return evecs @ inner @ evecs.mT


def _sqrt_cov(scale_tril: Tensor) -> Tensor:
    """Symmetric square root :math:`(LL^T)^{1/2}`, ``[*C, P, P]``."""
    return _SymSqrtm.apply(scale_tril @ scale_tril.mT)


class W2Projection(PrecisionScaledProjection):
    r"""W2 trust-region projection layer ("Wasserstein projection", Sec. 4 of [1]), commuting approximation.

    .. math::
        d_{\mathrm{mean}} = (\mu-\mu_o)^T\Sigma_o^{-1}(\mu-\mu_o) \le \epsilon_\mu, \qquad
        d_{\mathrm{cov}} = \|S_o^{-1}(S - S_o)\|_F^2 \le \epsilon_\Sigma,
        \qquad S = \Sigma^{1/2},\ S_o = \Sigma_o^{1/2}

    (``scale_prec=True``; with False the Euclidean :math:`\|\mu-\mu_o\|^2` and :math:`\|S - S_o\|_F^2`).
    Note: the mean part has no factor ½, as in [1] and its reference implementation (unlike the KL).

    Args:
        mean_bound (float): ε_μ > 0.
        cov_bound (float): ε_Σ > 0.
        scale_prec (bool): scale both parts by the old precision (default True).
        **kwargs: trust_region_coeff, entropy schedule, validate_args; see :class:`BaseProjection`.

    Examples:
        >>> import torch
        >>> proj = W2Projection(mean_bound=0.05, cov_bound=1e-3)
        >>> old = torch.eye(3)
        >>> mean_p, tril_p = proj(torch.ones(3), 2.0 * old, torch.zeros(3), old)
        >>> round(proj.distance(mean_p, tril_p, torch.zeros(3), old)[1].item(), 6)
        0.001

    References:
        [1] F. Otto, P. Becker, N. A. Vien, H. C. Ziesche, G. Neumann. "Differentiable Trust Region
            Layers for Deep Reinforcement Learning." ICLR, 2021.
    """

    kind = "w2"

    def _roots(self, scale_tril: Tensor, old_scale_tril: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """S_o, S - S_o and the covariance part ``[*C]``."""
        root = _sqrt_cov(scale_tril)  # S
        old_root = _sqrt_cov(old_scale_tril)  # S_o
        diff = root - old_root
        scaled = torch.linalg.solve(old_root, diff) if self.scale_prec else diff  # S_o⁻¹ (S - S_o)
        return old_root, diff, scaled.square().sum((-2, -1))

    def _cov_part(self, scale_tril: Tensor, old_scale_tril: Tensor) -> Tensor:
        return self._roots(scale_tril, old_scale_tril)[2]

    def _project_cov(self, scale_tril: Tensor, old_scale_tril: Tensor) -> Tensor:
        old_root, diff, cov_part = self._roots(scale_tril, old_scale_tril)
        active = cov_part > self.cov_bound
        # 1/(1+η) = sqrt(ε/d_cov); safe denominator keeps the unused `where` branch finite
        shrink = torch.sqrt(self.cov_bound / torch.where(active, cov_part, torch.ones_like(cov_part)))
        proj_root = old_root + diff * shrink[..., None, None]  # (S + η S_o)/(1 + η), Sec. 4 [1]
        proj_cov = proj_root @ proj_root.mT  # S̃² (S̃ symmetric)
        proj_cov = torch.where(active[..., None, None], proj_cov, scale_tril @ scale_tril.mT)
        tril = torch.linalg.cholesky(proj_cov)
        return torch.where(active[..., None, None], tril, scale_tril)
