"""Claim 2: BMP represents exact constant segments; ProDMP cannot.

``python -m erl.experiments.constant_segments size=short|full``

A 1-D target is constant on ``[0, 0.2]``, ``[0.4, 0.6]`` and ``[0.8, 1]`` (normalised time,
duration 1 s) with free transitions in between. Both MPs are regressed by least squares on the
samples **inside** the constant parts only (rows of the linear model ``y = Ψ w + b`` of
:class:`mp.base.MovementPrimitive`, selected by a mask; own solve, since ``mp.fit`` uses all rows).

Why BMP can be exact: a degree-``p`` B-spline on span ``[u_j, u_{j+1}]`` depends only on the
control points ``c_j … c_{j+p}`` (local support) and equals a constant ``v`` there iff those are
all ``v`` (partition of unity). With the knots aligned to the segment edges (``Δ = 1/(n − p)``
divides 0.2) and each transition ``≥ p`` spans wide, the three constant parts use disjoint sets of
control points, so all three constants are met exactly. Here ``p = 3``, ``n = 18`` (``Δ = 1/15``,
transitions of 3 spans). ProDMP gets the same number of learned weights per DoF.
"""

from __future__ import annotations

import time
from pathlib import Path

import hydra
import numpy as np
import torch

from erl.experiments.common import CONF_DIR, report, save_figure, save_json, settings
from mp import BMP, ProDMP

__all__ = ["run", "target_signal", "masked_fit", "main"]

NAME = "constant_segments"


def target_signal(u: torch.Tensor, segments: list, values: list) -> tuple[torch.Tensor, torch.Tensor]:
    """Target ``[T]`` and mask ``[T]`` (True inside a constant segment) on phase ``u``.

    Transitions are filled with a smooth (cosine) blend, only for plotting; they are not fitted.
    """
    y = torch.zeros_like(u)
    mask = torch.zeros_like(u, dtype=torch.bool)
    for (lo, hi), v in zip(segments, values):
        inside = (u >= lo - 1e-12) & (u <= hi + 1e-12)
        y[inside] = v
        mask |= inside
    for k in range(len(segments) - 1):
        lo, hi = segments[k][1], segments[k + 1][0]
        between = (u > lo) & (u < hi)
        r = (u[between] - lo) / (hi - lo)
        y[between] = values[k] + (values[k + 1] - values[k]) * 0.5 * (1 - torch.cos(torch.pi * r))
    return y, mask


def masked_fit(mp, times: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, ridge: float = 1e-12, **values):
    """Least squares of ``Ψ[mask] w = y[mask] − b[mask]`` for a 1-DoF MP; returns params ``[W]``.

    Ridge relative to the mean diagonal of the Gram matrix, as :meth:`mp.base.MovementPrimitive.fit`.
    """
    bv = mp.boundary_values(**values)
    psi, _, _ = mp.basis(times)  # [T, W]
    off, _, _ = mp.offset(times, bv)  # [T, 1]
    a, b = psi[mask], (target.unsqueeze(-1) - off)[mask]  # [M, W], [M, 1]
    gram = a.T @ a
    scale = torch.diagonal(gram).mean()
    w = torch.linalg.solve(gram + ridge * scale * torch.eye(gram.shape[0], dtype=gram.dtype), a.T @ b)
    return w[:, 0]


def run(cfg, out_dir) -> dict:
    """Run the experiment; writes ``constant_segments.png`` and ``constant_segments.json``.

    Args:
        cfg: settings (see ``conf/experiments/constant_segments.yaml``): ``num_times``,
            ``segments`` ([[lo, hi], ...] in normalised time), ``values``, ``bmp_num_basis``,
            ``bmp_degree``, ``prodmp`` options, ``ridge``.
        out_dir: output directory.

    Returns:
        ``{"max_dev": {"bmp": ..., "prodmp": ...}, "rms_dev": {...}, "num_weights": {...}, "paths": [...]}``.
    """
    s = settings(cfg)
    out_dir = Path(out_dir)
    t_start = time.perf_counter()
    dtype = torch.float64
    times = torch.linspace(0.0, 1.0, int(s["num_times"]), dtype=dtype)  # duration 1 s: t = u
    segments, seg_values = [tuple(x) for x in s["segments"]], [float(v) for v in s["values"]]
    target, mask = target_signal(times, segments, seg_values)
    y0 = torch.tensor([seg_values[0]], dtype=dtype)
    v0 = torch.zeros(1, dtype=dtype)
    bmp = BMP(num_dof=1, num_basis=int(s["bmp_num_basis"]), degree=int(s["bmp_degree"]), duration=1.0,
              start="pos+vel", end="none")
    pd = dict(s.get("prodmp") or {})
    prodmp = ProDMP(num_dof=1, num_basis=bmp.num_weights - 1, duration=1.0, alpha=pd.get("alpha", 25.0),
                    alpha_phase=pd.get("alpha_phase", 3.0), width_factor=pd.get("width_factor", 3.0))
    results, trajs = {"max_dev": {}, "rms_dev": {}, "num_weights": {}, "num_basis": {}}, {}
    for name, mp in (("bmp", bmp), ("prodmp", prodmp)):
        values = {"init_pos": y0, "init_vel": v0}
        params = masked_fit(mp, times, target, mask, ridge=float(s["ridge"]), **values)
        traj = mp.trajectory(params, times, **values)
        dev = (traj.pos[:, 0] - target)[mask].abs()
        results["max_dev"][name] = dev.max().item()
        results["rms_dev"][name] = dev.square().mean().sqrt().item()
        results["num_weights"][name] = mp.num_weights
        results["num_basis"][name] = mp.num_basis
        trajs[name] = traj.pos[:, 0].numpy()
    knots = bmp.knots.numpy()
    edges = sorted({e for seg in segments for e in seg})
    results["knots_aligned"] = bool(all(np.isclose(knots, e).any() for e in edges))
    results["seconds"] = time.perf_counter() - t_start

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    t = times.numpy()
    for ax in axes:
        for lo, hi in segments:
            ax.axvspan(lo, hi, color="0.9", zorder=0)
    axes[0].plot(t[mask], target[mask].numpy(), "k.", ms=2, label="target (fitted samples)")
    axes[0].plot(t, trajs["bmp"], label=f"BMP (n={bmp.num_basis}, W={bmp.num_weights})")
    axes[0].plot(t, trajs["prodmp"], label=f"ProDMP (W={prodmp.num_weights})")
    for k in np.unique(knots):
        axes[0].axvline(k, color="C0", lw=0.4, alpha=0.4)
    axes[0].set_xlabel("normalised time")
    axes[0].set_ylabel("position")
    axes[0].set_title("fit on the constant parts only (grey); thin lines: BMP knots")
    axes[0].legend(fontsize=7)
    for name, label in (("bmp", "BMP"), ("prodmp", "ProDMP")):
        err = np.where(mask.numpy(), np.abs(trajs[name] - target.numpy()), np.nan)
        axes[1].semilogy(t, np.maximum(err, 1e-17), label=f"{label}: max {results['max_dev'][name]:.2e}")
    axes[1].set_xlabel("normalised time")
    axes[1].set_ylabel("|deviation| inside constant parts")
    axes[1].set_title("deviation from the constant target (grey parts)")
    axes[1].legend(fontsize=7)
    fig_path = save_figure(fig, out_dir / "constant_segments.png")
    json_path = save_json(out_dir / "constant_segments.json", results)
    results["paths"] = [str(fig_path), str(json_path)]
    return results


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name=NAME)
def main(cfg) -> None:
    from hydra.core.hydra_config import HydraConfig

    out = run(cfg, HydraConfig.get().runtime.output_dir)
    for name, dev in out["max_dev"].items():
        print(f"[{NAME}] {name}: max deviation in constant parts {dev:.3e} (rms {out['rms_dev'][name]:.3e})")
    report(NAME, out["paths"])


if __name__ == "__main__":
    main()
