"""A one-entry cache of a function of a times tensor (the MPs' bases).

A loss evaluates an MP's basis at the same points at every policy step, each time in a new tensor,
and :meth:`mp.base.MovementPrimitive.basis` and ``offset`` read the same times one after the other.
``functools.lru_cache`` cannot key on a tensor's values, so this keeps the last call by hand.
"""

from __future__ import annotations

from typing import Callable, TypeVar

import torch
from torch import Tensor

__all__ = ["LastResult"]

R = TypeVar("R")


class LastResult:
    """The last ``compute(times)`` result, returned again for the same unchanged, grad-free ``times``
    tensor, or on the CPU for a tensor of equal values (shape, dtype and values compared; a GPU
    comparison would synchronise). It holds a copy of the values, so a change of the cached tensor in
    place is a miss, not a stale hit. Results are shared between calls: treat them as read-only."""

    def __init__(self) -> None:
        self._last: tuple | None = None

    def __call__(self, times: Tensor, compute: Callable[[Tensor], R]) -> R:
        last = self._last
        if last is not None and not times.requires_grad:
            same = last[0] is times and last[1] == times._version
            if not same and times.device.type == "cpu" and last[3].shape == times.shape:
                same = last[3].dtype == times.dtype and last[3].device == times.device and torch.equal(last[3], times)
            if same:
                return last[2]
        result = compute(times)
        if not times.requires_grad:
            self._last = (times, times._version, result, times.detach().clone())
        return result
