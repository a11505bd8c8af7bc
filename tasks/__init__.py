"""MuJoCo and analytic tasks as batched TorchRL environments with an episodic entry point.

Every task conforms to :class:`tasks.protocol.EpisodicTask` and declares its optional capabilities
(:class:`tasks.protocol.TaskCapabilities`); :data:`TASKS` names them all (tests/tasks/test_protocol.py
holds each to the protocol).
"""

from importlib import import_module

__all__ = ["BoxPushingEnv", "ViaPointEnv", "HopperJumpEnv", "HopperJumpSparseEnv", "MetaWorldEnv", "TASKS"]

#: every task class by name, with the module that defines it
TASKS = {"BoxPushingEnv": "tasks.box_pushing", "ViaPointEnv": "tasks.via_point", "HopperJumpEnv": "tasks.hopper_jump",
         "HopperJumpSparseEnv": "tasks.hopper_jump", "MetaWorldEnv": "tasks.metaworld"}


def __getattr__(name: str):
    # Lazy so that the cheap analytic task does not import MuJoCo.
    if name in TASKS:
        return getattr(import_module(TASKS[name]), name)
    raise AttributeError(f"module 'tasks' has no attribute {name!r}")
