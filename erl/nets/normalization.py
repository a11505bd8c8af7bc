"""Running mean/variance normalisation of contexts and step observations.

TorchRL's ``ObservationNorm``/``VecNorm`` are env transforms; here the statistics live
inside the networks (as buffers, so they are checkpointed with the ``state_dict``) and
are updated explicitly by the trainer once per iteration, so the old and new policy of
one update see the same normalisation.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["RunningNorm"]


class RunningNorm(nn.Module):
    """Normalise ``x`` ``[*B, F]`` by running statistics: ``clip((x - mean) / std)``.

    Statistics are merged with the parallel (Chan et al.) update in :meth:`update`;
    :meth:`forward` never changes them.

    Args:
        num_features: ``F``.
        clip: clip normalised values to ``[-clip, clip]``.
        eps: added to the variance.
        enabled: if False, :meth:`forward` is the identity.

    Examples:
        >>> norm = RunningNorm(3)
        >>> norm.update(torch.randn(100, 3) * 5 + 2)
        >>> norm(torch.randn(4, 3)).shape
        torch.Size([4, 3])
    """

    def __init__(self, num_features: int, clip: float = 10.0, eps: float = 1e-8, enabled: bool = True):
        super().__init__()
        self.clip, self.eps, self.enabled = clip, eps, enabled
        self.register_buffer("mean", torch.zeros(num_features))
        self.register_buffer("var", torch.ones(num_features))
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))

    @torch.no_grad()
    def update(self, x: Tensor) -> None:
        """Merge the statistics of a batch ``x`` ``[*B, F]``."""
        if not self.enabled:
            return
        x = x.reshape(-1, x.shape[-1]).to(self.mean)
        if x.shape[0]:
            self.merge(x.mean(0), x.var(0, unbiased=False), x.shape[0])

    @torch.no_grad()
    def merge(self, b_mean: Tensor, b_var: Tensor, n: int) -> None:
        """Merge a batch of ``n`` samples given by its mean and (biased) variance ``[F]``: the
        same update as :meth:`update` of that batch, for a batch this process holds only part of."""
        if not self.enabled or n == 0:
            return
        b_mean, b_var = b_mean.to(self.mean), b_var.to(self.mean)
        total = self.count + n
        delta = b_mean - self.mean
        frac = float(n / total)
        new_mean = self.mean + delta * frac
        m2 = self.var * float(self.count) + b_var * n + delta**2 * float(self.count) * n / float(total)
        self.mean.copy_(new_mean)
        self.var.copy_(m2 / float(total))
        self.count.copy_(total)

    def forward(self, x: Tensor) -> Tensor:
        if not self.enabled:
            return x
        return ((x - self.mean) / torch.sqrt(self.var + self.eps)).clamp(-self.clip, self.clip)

    def extra_repr(self) -> str:
        return f"{self.mean.shape[0]}, clip={self.clip}, enabled={self.enabled}"
