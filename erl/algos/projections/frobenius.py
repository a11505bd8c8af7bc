r"""Frobenius trust-region projection layer of [1].

Mean part: the squared Mahalanobis distance :math:`(\mu-\mu_o)^T\Sigma_o^{-1}(\mu-\mu_o)` (with
``scale_prec=True``, as in [1] and its reference implementation; note: no factor ½, unlike the KL
mean part) or the squared Euclidean distance (``scale_prec=False``). Covariance part: the squared
Frobenius norm :math:`\|\Sigma - \Sigma_o\|_F^2`. Both are projected by closed-form interpolation
("Frobenius projection", Sec. 4 of [1]):

.. math::
    \tilde\Sigma = \frac{\Sigma + \eta\Sigma_o}{1 + \eta}, \qquad
    \eta = \sqrt{\|\Sigma - \Sigma_o\|_F^2 / \epsilon_\Sigma} - 1,

which scales :math:`\Sigma - \Sigma_o` by :math:`1/(1+\eta)` and so meets the bound with equality;
:math:`\tilde\Sigma` is a convex combination of two SPD matrices, hence SPD, and :math:`\tilde L`
is its Cholesky factor.

References:
    [1] F. Otto, P. Becker, N. A. Vien, H. C. Ziesche, G. Neumann. "Differentiable Trust Region Layers
        for Deep Reinforcement Learning." ICLR, 2021. https://openreview.net/forum?id=qYZD-AO1Vn
"""

from __future__ import annotations

import torch
from torch import Tensor

from erl.algos.projections.base import PrecisionScaledProjection

__all__ = ["FrobeniusProjection"]


class FrobeniusProjection(PrecisionScaledProjection):
    r"""Frobenius trust-region projection layer ("Frobenius projection", Sec. 4 of [1]).

    .. math::
        d_{\mathrm{mean}} = (\mu-\mu_o)^T\Sigma_o^{-1}(\mu-\mu_o) \le \epsilon_\mu, \qquad
        d_{\mathrm{cov}} = \|\Sigma - \Sigma_o\|_F^2 \le \epsilon_\Sigma.

    Args:
        mean_bound (float): ε_μ > 0.
        cov_bound (float): ε_Σ > 0, in squared covariance units.
        scale_prec (bool): Mahalanobis (True, default) or Euclidean (False) mean distance.
        **kwargs: trust_region_coeff, entropy schedule, validate_args; see :class:`BaseProjection`.

    Examples:
        >>> import torch
        >>> proj = FrobeniusProjection(mean_bound=0.05, cov_bound=1e-3)
        >>> tril, old = torch.eye(3) * 1.5, torch.eye(3)
        >>> mean_p, tril_p = proj(torch.ones(3), tril, torch.zeros(3), old)
        >>> cov_diff = tril_p @ tril_p.mT - old @ old.mT
        >>> round(cov_diff.square().sum().item(), 6)
        0.001

    References:
        [1] F. Otto, P. Becker, N. A. Vien, H. C. Ziesche, G. Neumann. "Differentiable Trust Region
            Layers for Deep Reinforcement Learning." ICLR, 2021.
    """

    kind = "frobenius"

    def _cov_part(self, scale_tril: Tensor, old_scale_tril: Tensor) -> Tensor:
        diff = scale_tril @ scale_tril.mT - old_scale_tril @ old_scale_tril.mT  # Σ - Σ_o
        return diff.square().sum((-2, -1))  # ‖Σ - Σ_o‖²_F

    def _project_cov(self, scale_tril: Tensor, old_scale_tril: Tensor) -> Tensor:
        cov = scale_tril @ scale_tril.mT
        old_cov = old_scale_tril @ old_scale_tril.mT
        fro_sq = (cov - old_cov).square().sum((-2, -1))
        active = fro_sq > self.cov_bound
        # 1/(1+η) = sqrt(ε/‖Σ-Σ_o‖²); safe denominator keeps the unused `where` branch finite
        shrink = torch.sqrt(self.cov_bound / torch.where(active, fro_sq, torch.ones_like(fro_sq)))
        proj_cov = old_cov + (cov - old_cov) * shrink[..., None, None]  # (Σ + η Σ_o)/(1 + η), Sec. 4 [1]
        proj_cov = torch.where(active[..., None, None], proj_cov, cov)
        tril = torch.linalg.cholesky(proj_cov)
        return torch.where(active[..., None, None], tril, scale_tril)
