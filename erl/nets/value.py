"""Value networks: ``V(c)`` of a context (BBRL) and ``V(s_t)`` of a step observation (TCE)."""

from __future__ import annotations

from collections.abc import Sequence

from tensordict.nn import TensorDictModule
from torch import Tensor, nn

from erl.nets.normalization import RunningNorm
from erl.nets.policy import mlp

__all__ = ["ValueNet", "make_value_net", "VALUE_KEY"]

VALUE_KEY = "state_value"


class ValueNet(nn.Module):
    """``forward(x [*B, F]) -> value [*B, 1]``: an MLP of running-normalised inputs.

    Args:
        in_dim: ``F`` (context or observation size).
        hidden: hidden widths (default 2 × 256).
        activation: hidden activation.
        normalize_input: normalise inputs by running statistics (``self.norm``).
        output_gain: orthogonal-init gain of the output layer.
    """

    def __init__(
        self,
        in_dim: int,
        hidden: Sequence[int] = (256, 256),
        activation: str = "leaky_relu",
        normalize_input: bool = True,
        output_gain: float = 1.0,
    ):
        super().__init__()
        self.norm = RunningNorm(in_dim, enabled=normalize_input)
        self.net = mlp(in_dim, 1, hidden, activation, out_gain=output_gain)

    def forward(self, x: Tensor) -> Tensor:
        return self.net(self.norm(x))


def make_value_net(
    in_dim: int,
    in_key: str = "context",
    hidden: Sequence[int] = (256, 256),
    activation: str = "leaky_relu",
    normalize_input: bool = True,
    output_gain: float = 1.0,
) -> TensorDictModule:
    """:class:`ValueNet` as a ``TensorDictModule``: ``in_key`` → ``"state_value"`` ``[*B, 1]``."""
    net = ValueNet(in_dim, tuple(hidden), activation, normalize_input, output_gain)
    return TensorDictModule(net, in_keys=[in_key], out_keys=[VALUE_KEY])
