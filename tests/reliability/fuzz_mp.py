"""Seeded fuzzing of the MPs' public operations: every result is finite or a ValueError, and a
float32 likelihood agrees with float64 (within 1 %). Used by test_fuzz.py (a few dozen sets per
MP and dtype) and benchmarks/fuzz_mp.py (1,000 and more)."""

from __future__ import annotations

import re
from collections import Counter

import torch

from mp import BMP, ProDMP, ProMP

F64 = torch.float64
KINDS = ("bmp", "promp", "prodmp")


def _make(kind: str, g: torch.Generator):
    D = int(torch.randint(1, 4, (1,), generator=g))
    W = int(torch.randint(3, 9, (1,), generator=g))
    duration = float(10 ** torch.empty(1).uniform_(-1, 1, generator=g))
    if kind == "bmp":
        start, end = ("pos+vel", "vel") if torch.rand(1, generator=g) < 0.7 else ("pos", "none")
        return BMP(D, W + 3, int(torch.randint(2, 4, (1,), generator=g)), duration=duration, start=start, end=end)
    if kind == "promp":
        return ProMP(D, W, duration=duration)
    return ProDMP(D, W, duration=duration, auto_scale_basis=bool(torch.rand(1, generator=g) < 0.5))


def _finite(x) -> bool:
    return bool(torch.isfinite(x).all())


def fuzz(kind: str, dtype: torch.dtype, num_sets: int, seed: int = 0) -> dict:
    """Run ``num_sets`` random parameter sets; returns counts of ``ok``, named errors (by their
    first words) and the failures (silent NaN/inf, float32 off by > 1 %, other exceptions)."""
    g = torch.Generator().manual_seed(seed)
    counts: Counter = Counter()
    failures: list[str] = []
    for i in range(num_sets):
        mp = _make(kind, g)
        P, D, T = mp.num_params, mp.num_dof, 30
        B = 2
        # weights from tiny to beyond what the dtype holds: 1 set in 4 past 1e30 (float32) or 1e290 (float64)
        top = (30 if dtype == torch.float32 else 290) if torch.rand(1, generator=g) < 0.25 else 12
        scale = float(10 ** torch.empty(1).uniform_(-6 if top == 12 else top, top + 10, generator=g))
        mean = torch.randn(B, P, generator=g, dtype=F64) * scale
        L = torch.randn(B, P, P, generator=g, dtype=F64).tril()
        L.diagonal(dim1=-2, dim2=-1).copy_(10 ** torch.empty(B, P, dtype=F64).uniform_(-4, 0, generator=g))
        noise = float(10 ** torch.empty(1).uniform_(-6, 0, generator=g))
        vals = {k: torch.randn(B, D, generator=g, dtype=F64) * 2 for k in mp.required_values}
        times = torch.linspace(mp.t0, mp.t0 + mp.duration, T, dtype=F64)
        y = torch.randn(B, T, D, generator=g, dtype=F64)
        pts = torch.arange(0, T, 3)
        index = torch.stack([pts[:-1], pts[1:]], -1)
        cast = lambda x: x.to(dtype)  # noqa: E731
        vals_t = {k: cast(v) for k, v in vals.items()}
        ops = {
            "trajectory": lambda: mp.trajectory(cast(mean), cast(times), **vals_t).pos,
            "mean": lambda: mp.distribution(cast(mean), cast(L), cast(times), noise_std=noise, **vals_t).mean,
            "std": lambda: mp.distribution(cast(mean), cast(L), cast(times), noise_std=noise, **vals_t).std,
            "log_prob": lambda: mp.distribution(cast(mean), cast(L), cast(times), noise_std=noise, **vals_t).log_prob(cast(y)),
            "marginal_log_prob": lambda: mp.distribution(cast(mean), cast(L), cast(times), noise_std=noise,
                                                         **vals_t).marginal_log_prob(index, cast(y)),
            "fit": lambda: mp.fit(cast(times), cast(y), **({} if torch.rand(1, generator=g) < 0.5 else vals_t)),
        }
        for name, op in ops.items():
            try:
                out = op()
            except ValueError as err:
                counts[f"{name}: ValueError {re.sub(r'(?<![A-Za-z])[-+]?[0-9][0-9.]*(e[-+]?[0-9]+)?', 'N', ' '.join(str(err).split()[:6]))}"] += 1
                continue
            except Exception as err:  # noqa: BLE001 - anything else is a failure to report
                failures.append(f"set {i} {name}: {type(err).__name__}: {err}")
                continue
            if not _finite(out):
                failures.append(f"set {i} {name}: silent NaN/inf ({dtype}, weight scale {scale:.2g}, noise {noise:.2g})")
                continue
            counts[f"{name}: ok"] += 1
            if dtype == torch.float32 and name in ("log_prob", "marginal_log_prob"):
                d64 = mp.distribution(mean, L, times, noise_std=noise, **vals)
                ref = d64.log_prob(y) if name == "log_prob" else d64.marginal_log_prob(index, y)
                rel = ((out.double() - ref).abs() / ref.abs().clamp(min=1.0)).max().item()
                if rel > 1e-2:
                    failures.append(f"set {i} {name}: float32 {rel:.1%} off float64 (weight scale {scale:.2g}, noise {noise:.2g})")
    return {"counts": counts, "failures": failures}
