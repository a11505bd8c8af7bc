"""One batch of episodes split over several task instances (processes, Ray workers).

A task built with ``shard=(offset, total)`` holds episodes ``offset .. offset + N - 1`` of a batch
of ``total`` episodes. Its full resets draw the randomness of all ``total`` episodes, in the order
one instance of batch ``total`` draws it, and keep their own rows: with the same seed, the shards
of a batch together reset exactly what one unsharded instance resets. Each full reset also leaves
``batch_contexts`` (``[total, C]``), the contexts of the whole batch, for statistics that must not
depend on the split (erl's context normaliser).
"""

from __future__ import annotations

__all__ = ["check_shard"]


def check_shard(shard, num_envs: int) -> tuple[int, int]:
    """``(offset, total)`` of a task of ``num_envs`` episodes; ``None`` is the whole batch ``(0, num_envs)``."""
    if shard is None:
        return 0, num_envs
    try:
        offset, total = (int(v) for v in shard)
    except (TypeError, ValueError):
        raise ValueError(f"shard must be (offset, total), got {shard!r}") from None
    if total < num_envs or not 0 <= offset <= total - num_envs:
        raise ValueError(f"shard={tuple(shard)!r} does not hold the task's {num_envs} episodes: "
                         f"need 0 <= offset <= total - {num_envs}")
    return offset, total
