"""Claim 1 (expressiveness): least-squares fits of BMP, ProMP and ProDMP to digit trajectories.

``python -m erl.experiments.regression size=short|full``

Fits every MP to ``num_samples`` 3-s, 2-D digit-writing trajectories (:mod:`erl.experiments.digits`)
by ridge regression (:meth:`mp.base.MovementPrimitive.fit`, relative ridge 1e-10, float64) for a
range of model sizes and plots ``log10`` of the mean squared position error, as Fig. 3 of [1]
(there on 20,000 trajectories of a synthetic digit set).

Fair counting: the x-axis is ``W``, the number of **learned weights per DoF**; boundary values
that an MP takes from the demonstration (start position, start velocity) are not counted.

* BMP (degree 3, start ``pos+vel``, end free): ``num_basis = W + 2`` control points, the two
  first fixed by ``y_0, ẏ_0`` (Sec. III-B of [1]);
* ProMP: ``num_basis = W`` normalised RBFs, offset by ``y_0``;
* ProDMP: ``num_basis = W − 1`` forcing weights + the goal, started at ``y_0, ẏ_0``.

References:
    [1] Liao, W., Li, G., Zhou, H., Lioutikov, R. and Neumann, G. (2024). BMP: Bridging the Gap
        between B-Spline and Movement Primitives. arXiv:2411.10336.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import hydra
import numpy as np
import torch

from erl.experiments.common import CONF_DIR, report, save_figure, save_table, settings
from erl.experiments.digits import make_digits
from mp import BMP, ProDMP, ProMP

__all__ = ["run", "make_mp", "fit_mse", "main"]

NAME = "regression"
MP_NAMES = ("bmp", "promp", "prodmp")


def make_mp(name: str, num_weights: int, duration: float, opts: dict | None = None):
    """The MP ``name`` with ``num_weights`` learned weights per DoF (see the module docstring)."""
    opts = dict(opts or {})
    if name == "bmp":
        return BMP(num_dof=2, num_basis=num_weights + 2, degree=opts.get("degree", 3), duration=duration,
                   start="pos+vel", end="none")
    if name == "promp":
        return ProMP(num_dof=2, num_basis=num_weights, duration=duration, width_factor=opts.get("width_factor", 3.0),
                     start_offset=True)
    if name == "prodmp":
        return ProDMP(num_dof=2, num_basis=num_weights - 1, duration=duration, alpha=opts.get("alpha", 25.0),
                      alpha_phase=opts.get("alpha_phase", 3.0), width_factor=opts.get("width_factor", 3.0),
                      auto_scale_basis=opts.get("auto_scale_basis", False), relative_goal=opts.get("relative_goal", False))
    raise ValueError(f"unknown MP {name!r}; choose from {list(MP_NAMES)}")


def fit_mse(mp, times: torch.Tensor, pos: torch.Tensor, vel: torch.Tensor, ridge: float, chunk: int = 4096) -> float:
    """Mean squared position error of the least-squares fit over all trajectories, samples and DoFs."""
    total, count = 0.0, 0
    for lo in range(0, pos.shape[0], chunk):
        p, v = pos[lo : lo + chunk], vel[lo : lo + chunk]
        values = {"init_pos": p[:, 0], "init_vel": v[:, 0]}
        params = mp.fit(times, p, vel=v, ridge=ridge, **{k: values[k] for k in mp.required_values})
        traj = mp.trajectory(params, times, **{k: values[k] for k in mp.required_values})
        total += (traj.pos - p).square().sum().item()
        count += p.numel()
    return total / count


def run(cfg, out_dir) -> dict:
    """Run the experiment; writes ``regression.png`` and ``regression.csv`` into ``out_dir``.

    Args:
        cfg: settings (dict, dataclass or DictConfig; see ``conf/experiments/regression.yaml``):
            ``num_samples``, ``seed``, ``duration``, ``num_times``, ``num_weights`` (list),
            ``ridge``, ``mps`` (list), per-MP options ``mp_opts``.
        out_dir: output directory.

    Returns:
        ``{"num_weights": [...], "mse": {mp: [...]}, "log10_mse": {...}, "seconds": ..., "paths": [...]}``.
    """
    s = settings(cfg)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    data = make_digits(int(s["num_samples"]), seed=int(s["seed"]), duration=float(s["duration"]),
                       num_times=int(s["num_times"]))
    times = torch.as_tensor(data["times"], dtype=torch.float64)
    pos = torch.as_tensor(data["pos"], dtype=torch.float64)
    vel = torch.as_tensor(data["vel"], dtype=torch.float64)
    widths = [int(w) for w in s["num_weights"]]
    mps = list(s.get("mps", MP_NAMES))
    mse = {name: [] for name in mps}
    rows = []
    for w in widths:
        row = {"num_weights": w}
        for name in mps:
            mp = make_mp(name, w, float(s["duration"]), (s.get("mp_opts") or {}).get(name))
            err = fit_mse(mp, times, pos, vel, float(s["ridge"]))
            mse[name].append(err)
            row[f"{name}_num_basis"] = mp.num_basis
            row[f"{name}_mse"] = err
            row[f"{name}_log10_mse"] = math.log10(err)
        rows.append(row)
    seconds = time.perf_counter() - t_start

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    labels = {"bmp": "BMP (deg 3, start pos+vel)", "promp": "ProMP", "prodmp": "ProDMP"}
    for name in mps:
        axes[0].plot(widths, np.log10(mse[name]), "o-", ms=3, label=labels.get(name, name))
    axes[0].set_xlabel("learned weights per DoF W")
    axes[0].set_ylabel("log10 MSE")
    axes[0].set_title(f"Least-squares fit of {s['num_samples']} digit trajectories")
    axes[0].grid(alpha=0.3)
    axes[0].legend()
    # one example fit at W = 8 (or the first width)
    w_ex = 8 if 8 in widths else widths[0]
    ex = slice(0, 1)
    axes[1].plot(pos[ex, :, 0].T, pos[ex, :, 1].T, "k-", lw=3, alpha=0.3, label="data")
    for name in mps:
        mp = make_mp(name, w_ex, float(s["duration"]), (s.get("mp_opts") or {}).get(name))
        values = {"init_pos": pos[ex, 0], "init_vel": vel[ex, 0]}
        kw = {k: values[k] for k in mp.required_values}
        params = mp.fit(times, pos[ex], vel=vel[ex], ridge=float(s["ridge"]), **kw)
        traj = mp.trajectory(params, times, **kw)
        axes[1].plot(traj.pos[0, :, 0], traj.pos[0, :, 1], lw=1.2, label=labels.get(name, name))
    axes[1].set_aspect("equal")
    axes[1].set_title(f"example fit, W = {w_ex}")
    axes[1].set_xlabel("x")
    axes[1].set_ylabel("y")
    axes[1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    fig_path = save_figure(fig, out_dir / "regression.png")
    table_path = save_table(out_dir / "regression.csv", rows)
    return {"num_weights": widths, "mse": mse, "log10_mse": {k: [math.log10(v) for v in vs] for k, vs in mse.items()},
            "num_samples": int(s["num_samples"]), "seconds": seconds, "paths": [str(fig_path), str(table_path)]}


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name=NAME)
def main(cfg) -> None:
    from hydra.core.hydra_config import HydraConfig

    out = run(cfg, HydraConfig.get().runtime.output_dir)
    for name, vals in out["log10_mse"].items():
        print(f"[{NAME}] {name}: log10 MSE " + ", ".join(f"W={w}: {v:.2f}" for w, v in zip(out["num_weights"], vals)))
    report(NAME, out["paths"])


if __name__ == "__main__":
    main()
