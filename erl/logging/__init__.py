"""Rollout logging and replay: rerun (``.rrd``) and MCAP (``.mcap``, Foxglove) loggers with TorchRL's
``Logger`` interface, and readers that give the logged episodes back as tensors.

Examples:
    >>> from erl.logging import McapLogger, RerunLogger, MultiLogger
    >>> logger = MultiLogger(RerunLogger(run_dir, dt=env.dt), McapLogger(run_dir, dt=env.dt))  # doctest: +SKIP
    >>> logger.log_episodes(it, env.run_episodes(pos_des, vel_des), geoms=env.render_geoms(),
    ...                     body_names=env.body_names, pos_std=pos_std, vel_std=vel_std)  # doctest: +SKIP
    >>> logger.log_scalar("train/success_rate", rate, step=it)  # doctest: +SKIP
    >>> from erl.logging import read_mcap
    >>> [ep.data["pos"].shape for ep in read_mcap(run_dir)]  # doctest: +SKIP
"""

from erl.logging.base import EpisodeLogger, LogFileError, LoggingFailedWarning, RolloutLogger
from erl.logging.episode import EpisodeRecord, Scene, make_record
from erl.logging.mcap_logger import McapLogger
from erl.logging.multi import MultiLogger, make_logger
from erl.logging.reader import (
    LoggedEpisode,
    LoggedIteration,
    LogTruncatedWarning,
    McapRun,
    RrdRecording,
    iter_episodes,
    read_mcap,
    read_rrd,
)

# rerun-sdk takes about a second to import: it is imported when a rerun logger or blueprint is first
# asked for (PEP 562), not by every run that logs to CSV or MCAP only, nor by every collector worker
_LAZY = {"RerunLogger": "erl.logging.rerun_logger", "make_blueprint": "erl.logging.rerun_logger"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


__all__ = [
    "EpisodeLogger",
    "EpisodeRecord",
    "LogFileError",
    "LogTruncatedWarning",
    "LoggedEpisode",
    "LoggedIteration",
    "LoggingFailedWarning",
    "McapLogger",
    "McapRun",
    "MultiLogger",
    "RerunLogger",
    "RolloutLogger",
    "RrdRecording",
    "Scene",
    "iter_episodes",
    "make_blueprint",
    "make_logger",
    "make_record",
    "read_mcap",
    "read_rrd",
]
