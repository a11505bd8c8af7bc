"""Python side of the C kernel ``mp._cpairs``: block plan and threads.

The kernel computes the Cholesky factors of grouped trajectory marginals (see the comment at
the top of ``mp/_cpairs.c``) for gradient-free calls; with autograd,
:class:`mp.distribution.TrajectoryDistribution` runs its PyTorch path instead.
"""

from __future__ import annotations

import ctypes
import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch
from torch import Tensor

try:  # built from mp/_cpairs.c by setup.py; optional, as the build skips it without a compiler
    from mp import _cpairs
except ImportError:  # pragma: no cover - depends on the build
    _cpairs = None


def _torch_openmp() -> ctypes.CDLL | None:
    """The OpenMP runtime PyTorch loaded (libgomp, or a runtime with its GOMP_* entry points,
    such as LLVM's libomp or Intel's libiomp5), found among the mapped libraries; None if there
    is none or the platform has no /proc/self/maps."""
    if "OpenMP" not in torch.__config__.parallel_info():
        return None
    try:
        with open("/proc/self/maps") as maps:
            paths = {line.split()[-1] for line in maps if line.rstrip().endswith((".so", ".so.1", ".so.5"))}
    except OSError:
        return None
    torch_dir = os.path.dirname(torch.__file__)
    # PyTorch's own copy first (another package may have mapped a second runtime)
    for path in sorted(paths, key=lambda p: (not p.startswith(torch_dir), p)):
        name = os.path.basename(path)
        if name.startswith(("libgomp", "libomp", "libiomp5")):
            try:
                lib = ctypes.CDLL(path)  # already loaded: the same instance
                lib.GOMP_parallel, lib.omp_get_num_threads, lib.omp_get_thread_num  # noqa: B018
                return lib
            except (OSError, AttributeError):
                continue
    return None


_OPENMP = _torch_openmp() if _cpairs is not None else None
if _OPENMP is not None:
    _cpairs.set_openmp(*(ctypes.cast(getattr(_OPENMP, f), ctypes.c_void_p).value
                         for f in ("GOMP_parallel", "omp_get_num_threads", "omp_get_thread_num")))

__all__ = ["available", "block_plan", "check_tril", "not_positive_definite", "pair_factors",
           "supports", "thread_pool"]

_POOLS: dict[tuple[int, int], ThreadPoolExecutor] = {}


def thread_pool(workers: int) -> ThreadPoolExecutor:
    """A pool of ``workers`` threads for this process (a forked child makes its own).

    The kernel and PyTorch's ops release the GIL, so work split over it runs in parallel.
    """
    key = (os.getpid(), workers)
    if key not in _POOLS:
        _POOLS[key] = ThreadPoolExecutor(workers, thread_name_prefix="mp-marginal")
    return _POOLS[key]


def available() -> bool:
    """Whether the compiled kernel was built and imported."""
    return _cpairs is not None


_DTYPES = (torch.float32, torch.float64)


def supports(*tensors: Tensor) -> bool:
    """Whether the kernel was built and can read these tensors (CPU, float32 or float64)."""
    return _cpairs is not None and all(t.device.type == "cpu" and t.dtype in _DTYPES for t in tensors)


def not_positive_definite(detail: str = "") -> ValueError:
    """The error of both paths when a grouped marginal covariance cannot be factored."""
    return ValueError(
        f"the marginal covariance is not positive definite{detail} (points with zero variance, e.g. a start "
        "fixed by boundary conditions, or repeated indices); raise noise_std"
    )


def _split(N: int) -> list[tuple[int, int]]:
    """``[lo, hi)`` ranges of ``N`` elements, one per thread of ``torch.get_num_threads()``."""
    workers = max(1, min(torch.get_num_threads(), N))
    return [(N * i // workers, N * (i + 1) // workers) for i in range(workers)]


def _run(fn: Callable, args: tuple, N: int) -> list:
    """``fn(*args, lo, hi, threads)`` on ``torch.get_num_threads()`` threads: PyTorch's own
    OpenMP threads when its runtime was found (one call), else this thread and the pool (one
    call per range of :func:`_split`)."""
    if _OPENMP is not None:
        return [fn(*args, 0, N, torch.get_num_threads())]
    bounds = _split(N)
    rest = [thread_pool(len(bounds) - 1).submit(fn, *args, *r, 1) for r in bounds[1:]] if len(bounds) > 1 else []
    first = fn(*args, *bounds[0], 1)
    return [first] + [f.result() for f in rest]


def check_tril(L: Tensor) -> tuple[int, float, float] | None:
    """One pass over a contiguous CPU ``[*B, P, P]`` factor: (NaN/inf count, max |strict upper|,
    min diagonal); None where the kernel does not apply (then check with PyTorch)."""
    if not supports(L) or not L.is_contiguous() or L.numel() == 0:
        return None
    P = L.shape[-1]
    N = L.numel() // (P * P)
    parts = _run(_cpairs.check_tril, (L.data_ptr(), L.dtype == torch.float64, P), N)
    return sum(p[0] for p in parts), max(p[1] for p in parts), min(p[2] for p in parts)


def block_plan(inv: Tensor, Q: int, UQ: int) -> tuple[Tensor, Tensor]:
    """Gram blocks each batch element needs, and where each covariance entry finds its block.

    Row ``a = q·K + k`` of group ``s`` is basis row ``inv[s, k]·Q + q``. The entry
    ``((d, a), (e, c))`` is ``G_xy[d, e]`` with ``x, y`` the rows of ``a, c``; only blocks with
    ``x >= y`` are computed (``G_yx = G_xyᵀ``), so each pair of points shared by several
    groups (TCE's consecutive pairs share every inner point) is contracted once.

    Returns:
        ``pairs`` ``[NP, 2]`` (x, y) and ``lut`` ``[S, QK, QK]`` = ``2·block + transposed``.
    """
    S, K = inv.shape
    q = torch.arange(Q, device=inv.device).view(Q, 1)
    rowid = (inv.unsqueeze(-2) * Q + q).reshape(S, Q * K)  # [S, QK], a = q K + k
    ra = rowid.unsqueeze(-1).expand(S, Q * K, Q * K)
    rc = rowid.unsqueeze(-2).expand(S, Q * K, Q * K)
    flip = ra < rc
    key = torch.maximum(ra, rc) * UQ + torch.minimum(ra, rc)
    uniq, block = torch.unique(key, return_inverse=True)
    pairs = torch.stack([uniq // UQ, uniq % UQ], dim=-1).contiguous()
    lut = (2 * block + flip.long()).contiguous()
    return pairs, lut


def pair_factors(L: Tensor, rows: Tensor, inv: Tensor, Q: int, var: float, dtype: torch.dtype) -> Tensor:
    """Cholesky factors ``[N, S, n, n]`` (``dtype``, ``n = D·Q·K``) of grouped marginal covariances.

    Args:
        L: ``[N, P, P]`` weight-covariance factor (float32 or float64, CPU); its strict upper
            triangle is not read.
        rows: ``[UQ, W]`` or ``[N, UQ, W]`` float64 basis rows of the distinct points, row
            ``u·Q + q`` for point ``u`` and derivative order ``q``.
        inv: ``[S, K]`` index of each group's points into the distinct ones.
        Q: derivative orders per point (1, or 2 for positions and velocities).
        var: observation-noise variance added to the diagonal.
        dtype: float32 or float64, the factor's dtype.

    Raises:
        ValueError: if a covariance is not positive definite (or holds NaN).
    """
    if _cpairs is None:
        raise RuntimeError("mp._cpairs was not built (no C compiler at install time)")
    N, P, _ = L.shape
    S, K = inv.shape
    UQ, W = rows.shape[-2:]
    D = P // W
    if D * W != P or L.dtype not in _DTYPES or dtype not in _DTYPES:
        raise ValueError(f"pair_factors: P = {P} with W = {W}, L {L.dtype}, out {dtype}")
    L = L.detach().contiguous()
    rows = rows.detach().to(torch.float64).contiguous()
    pairs, lut = block_plan(inv.to(torch.int64), Q, UQ)
    n = D * Q * K
    # allocated by NumPy (plain malloc): with THP_MEM_ALLOC_ENABLE=1, which the full covariance
    # wants, torch.empty gives every large tensor fresh huge-page-advised memory, and faulting
    # it in cost 3-12 ms per call for the 19 MB of TCE's factors; malloc reuses freed memory
    out = torch.from_numpy(np.empty((N, S, n, n), dtype=np.float64 if dtype == torch.float64 else np.float32))
    args = (
        L.data_ptr(), L.dtype == torch.float64, rows.data_ptr(), rows.dim() == 3, pairs.data_ptr(),
        lut.data_ptr(), float(var), out.data_ptr(), dtype == torch.float64, D, W, UQ, S, Q * K, pairs.shape[0],
    )
    bad = sum(_run(_cpairs.pair_factors, args, N))
    if bad:
        raise not_positive_definite(f" ({bad} non-positive pivots)")
    return out
