"""The training device, checked before any work with what to do when it is not there, and the
number of torch threads a run uses."""

from __future__ import annotations

import os

import torch

__all__ = ["resolve_device", "torch_threads", "parallel_jobs"]

_CUDA_INSTALL = ("install a CUDA build of PyTorch, e.g. `pip install torch==2.13.0 --index-url "
                 "https://download.pytorch.org/whl/cu128` (pick the CUDA version of your driver), then reinstall erl")


def resolve_device(name: str) -> torch.device:
    """``torch.device(name)`` if this machine can run on it, else a ValueError saying why and what to do.

    The physics always runs on CPU threads; the device holds the networks and their updates.
    """
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError) as err:
        raise ValueError(f"device={name!r} is not a device; use cpu, cuda or cuda:N ({err})") from None
    if device.type == "cpu":
        return device
    if device.type == "cuda":
        if torch.version.cuda is None:
            raise ValueError(f"device={name!r}, but this PyTorch ({torch.__version__}) was built without CUDA: "
                             f"{_CUDA_INSTALL}; or train with device=cpu")
        if not torch.cuda.is_available():
            raise ValueError(f"device={name!r}, but PyTorch sees no CUDA GPU (driver missing or CUDA_VISIBLE_DEVICES "
                             "hides them); check `nvidia-smi`, or train with device=cpu")
        count = torch.cuda.device_count()
        if device.index is not None and device.index >= count:
            raise ValueError(f"device={name!r}, but this machine has {count} CUDA GPU(s): cuda:0..cuda:{count - 1}")
        return device
    if device.type == "mps" and torch.backends.mps.is_available():
        return device
    raise ValueError(f"device={name!r} is not available here; erl trains on cpu or cuda[:N]")


def parallel_jobs() -> int | None:
    """How many jobs the running Hydra multirun's launcher runs at once on this machine (joblib's
    ``n_jobs``; -1: one per core), or None outside such a launcher (a lone run, the basic launcher's
    one-after-another, a cluster launcher whose jobs each get their own cores)."""
    try:
        from hydra.core.hydra_config import HydraConfig
        from hydra.types import RunMode

        if not HydraConfig.initialized() or HydraConfig.get().mode != RunMode.MULTIRUN:
            return None
        launcher = HydraConfig.get().launcher
    except (ImportError, ValueError):
        return None
    if "joblib" not in str(launcher.get("_target_", "")).lower():
        return None
    jobs = int(launcher.get("n_jobs") or 1)
    return (os.cpu_count() or 1) if jobs < 0 else jobs


def torch_threads(num_threads: int | None) -> tuple[int, str]:
    """``(threads, reason)``: ``num_threads`` (the config's ``num_threads``) when set; else (None) the
    environment's ``OMP_NUM_THREADS`` when set (the variable every OpenMP program and torch itself
    read, so that a process told to use one thread does not take every core); else every core this
    process may use for a lone run, and the cores divided among the jobs of a parallel launcher (one
    each when there are as many jobs as cores), so that parallel runs do not oversubscribe the
    machine."""
    if num_threads is not None:
        return int(num_threads), "num_threads"
    omp = os.environ.get("OMP_NUM_THREADS", "").strip()
    if omp:
        # OpenMP allows a nested list ("4,2"): the first entry is the outermost level's, the one torch uses
        first = omp.split(",")[0].strip()
        if not first.isdigit() or int(first) < 1:
            raise ValueError(
                f"OMP_NUM_THREADS={omp!r} is not a positive integer; set it to the number of threads "
                f"(e.g. OMP_NUM_THREADS=1), unset it, or set the config's num_threads"
            )
        return int(first), f"num_threads=null: OMP_NUM_THREADS={omp}"
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    jobs = parallel_jobs()
    if jobs is not None and jobs > 1:
        return max(1, cores // jobs), f"num_threads=null: {cores} cores shared by the launcher's {jobs} jobs at once"
    return cores, f"num_threads=null: every core ({cores}) of this lone run"
