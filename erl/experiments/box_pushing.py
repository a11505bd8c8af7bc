"""Claim 5: box pushing with BMP and ProDMP under BBRL and TCE, and the joint-3 velocity profile.

``python -m erl.experiments.box_pushing size=short|full [skip_train=true]``

1. Launches the sweep ``python -m erl.train -m mp=bmp,prodmp algo=bbrl,tce seed=0,1,2,3
   task=box_pushing_dense iterations=… hydra.sweep.dir=…`` as a subprocess (``skip_train=true``
   only re-plots an existing sweep). Both MPs have 9 basis per DoF in total (``conf/mp/``: BMP 9
   control points, 3 of them fixed by start position/velocity and end velocity 0; ProDMP 8 + goal).
2. Plots the success rate against environment interactions, mean ± std over seeds, from each
   run's ``metrics.csv`` (:mod:`erl.metrics`; columns ``train/interactions`` and
   ``train/success_rate`` / ``eval/success_rate``).
3. Plots the velocity of joint 3 (``joint3``, index 2) over the 2-s episode for both MPs from the
   final checkpoint's **mean policy** on a reset context (``source="checkpoint"``). When there is no
   checkpoint (or with ``profile_source=prior``), it falls back to weights drawn from the trainer's
   initial policy, ``N(0, init_std² I)``, with the trainer's boundary values (start at rest at
   ``init_pos``, BMP's end velocity 0); the output then says so. BMP starts and ends at exactly
   zero velocity by construction; ProDMP's end velocity is not zero.

References:
    [1] Liao, W., Li, G., Zhou, H., Lioutikov, R. and Neumann, G. (2024). BMP: Bridging the Gap
        between B-Spline and Movement Primitives. arXiv:2411.10336 (Sec. V-D, box pushing).
"""

from __future__ import annotations

import importlib.util
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import hydra
import numpy as np
import torch

from erl.experiments.common import CONF_DIR, REPO_ROOT, report, save_figure, save_json, save_table, settings
from erl.paths import conf_dir

__all__ = ["run", "check_trainer", "sweep_command", "launch_sweep", "find_runs", "learning_curves",
           "velocity_profiles", "make_train_mp", "main"]

NAME = "box_pushing"
TRAIN_CONF = conf_dir()


def check_trainer() -> None:
    """Raise a RuntimeError naming what is missing when ``erl.train`` or the task cannot be imported."""
    missing = [m for m in ("erl.train", "tasks.box_pushing") if importlib.util.find_spec(m) is None]
    if missing:
        raise RuntimeError(
            f"the box-pushing experiment needs {missing}, which are not importable from {REPO_ROOT}; "
            "it launches `python -m erl.train` with task=box_pushing_dense. Install/land the trainer and the "
            "task first, or run with profiles_only=true for the velocity profiles only (from the untrained prior)."
        )
    for group, name in (("task", "box_pushing_dense"), ("algo", "bbrl"), ("algo", "tce"), ("mp", "bmp"), ("mp", "prodmp")):
        if not (TRAIN_CONF / group / f"{name}.yaml").exists():
            raise RuntimeError(f"erl.train's config {TRAIN_CONF / group / (name + '.yaml')} is missing")


def sweep_command(s: dict, sweep_dir: Path) -> list[str]:
    """The ``erl.train`` multirun command line for the settings ``s``."""
    # seed first: Hydra runs the product in this order, so an interrupted sweep has whole seeds of every group
    cmd = [sys.executable, "-m", "erl.train", "-m", f"seed={','.join(str(x) for x in s['seeds'])}",
           f"mp={','.join(s['mps'])}", f"algo={','.join(s['algos'])}", f"task={s['task']}",
           f"iterations={int(s['iterations'])}", f"hydra.sweep.dir={sweep_dir}", f"name={s['run_name']}"]
    if s.get("launcher"):
        cmd.append(f"hydra/launcher={s['launcher']}")
    cmd += [str(o) for o in (s.get("overrides") or [])]
    return cmd


def launch_sweep(s: dict, sweep_dir: Path) -> float:
    """Run the sweep in a subprocess from the repository root; returns its wall time in s."""
    check_trainer()
    cmd = sweep_command(s, sweep_dir)
    print(f"[{NAME}] launching: {' '.join(cmd)}", flush=True)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=REPO_ROOT, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    if proc.returncode != 0:
        raise RuntimeError(f"the erl.train sweep failed with exit code {proc.returncode}; command: {' '.join(cmd)}")
    return time.perf_counter() - t0


def find_runs(sweep_dir: Path, mps, algos) -> dict[tuple[str, str], dict[int, Path]]:
    """Run directories ``{(algo, mp): {seed: dir}}`` under ``sweep_dir`` (``<algo>_<mp>_<task>/seed_<k>``)."""
    runs: dict[tuple[str, str], dict[int, Path]] = {}
    for metrics in sorted(Path(sweep_dir).glob("*/seed_*/metrics.csv")):
        run_dir = metrics.parent
        group = run_dir.parent.name
        for algo in algos:
            for mp in mps:
                if group.startswith(f"{algo}_{mp}_"):
                    seed = int(run_dir.name.split("_")[-1])
                    runs.setdefault((algo, mp), {})[seed] = run_dir
    return runs


def learning_curves(runs, column: str, x_column: str = "train/interactions") -> dict:
    """Mean and std over seeds of ``column`` against ``x_column`` per ``(algo, mp)``.

    Seeds are aligned on the shortest run; NaN cells (e.g. iterations without evaluation) are dropped.
    """
    from erl.metrics import read_metrics

    out = {}
    for key, seeds in runs.items():
        xs, ys = [], []
        for _, run_dir in sorted(seeds.items()):
            rows = read_metrics(run_dir / "metrics.csv")
            if not rows or column not in rows[0] and not any(column in r for r in rows):
                raise KeyError(f"{run_dir / 'metrics.csv'} has no column {column!r}; columns: {sorted(rows[0]) if rows else []}")
            pts = [(r[x_column], r[column]) for r in rows if not math.isnan(r.get(column, math.nan))]
            xs.append(np.array([p[0] for p in pts]))
            ys.append(np.array([p[1] for p in pts]))
        n = min(len(x) for x in xs)
        x = np.mean([x[:n] for x in xs], axis=0)
        y = np.stack([y[:n] for y in ys])
        out[key] = {"interactions": x, "mean": y.mean(0), "std": y.std(0), "num_seeds": len(xs), "per_seed": y}
    return out


def _schema(name: str):
    try:
        import erl.config as ec

        return {"bmp": ec.BMPConfig, "prodmp": ec.ProDMPConfig, "promp": ec.ProMPConfig}[name]
    except (ImportError, AttributeError, KeyError):
        return None


def make_train_mp(name: str, num_dof: int, duration: float):
    """The MP exactly as ``erl.train`` builds it from ``conf/mp/<name>.yaml`` (without a Hydra app)."""
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    path = TRAIN_CONF / "mp" / f"{name}.yaml"
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist; MP configs: {sorted(p.stem for p in path.parent.glob('*.yaml'))}")
    raw = OmegaConf.load(path)
    raw = OmegaConf.create({k: v for k, v in OmegaConf.to_container(raw).items() if k != "defaults"})
    schema = _schema(name)
    cfg = OmegaConf.merge(OmegaConf.structured(schema), raw) if schema is not None else raw
    if "_target_" not in cfg:
        raise ValueError(f"{path} has no _target_ and erl.config has no schema for {name!r}")
    kwargs = {"num_dof": num_dof, "duration": cfg.get("duration") or duration}
    return instantiate(cfg, **kwargs)


def _boundary_values(mp, init_pos, init_vel):
    try:
        from erl.execution import boundary_values

        return boundary_values(mp, init_pos, init_vel)
    except ImportError:  # the same rule as erl.execution: start state, end velocity 0
        avail = {"init_pos": init_pos, "init_vel": init_vel, "end_vel": torch.zeros_like(init_vel)}
        return {k: avail[k] for k in mp.required_values}


def _profile_from_checkpoint(run_dir: Path, joint: int, times: torch.Tensor):
    """Joint velocity of the checkpoint's mean policy on the first reset context, or None."""
    try:
        from omegaconf import OmegaConf

        from erl.checkpoint import load_checkpoint
        from erl.policy import MEAN_KEY
        from erl.train import build
    except ImportError:
        return None
    ckpt = load_checkpoint(run_dir)
    if ckpt is None:
        return None
    cfg = OmegaConf.create(ckpt["config"])
    parts = build(cfg)
    env, mp, policy = parts["env"], parts["mp"], parts["policy"]
    policy.load_state_dict(ckpt["policy"])
    policy.eval()
    with torch.no_grad():
        td = env.reset()
        td = policy(td)
        mean = td[MEAN_KEY][:1].to(torch.float64)
        init_pos, init_vel = td["init_pos"][:1].to(torch.float64), td["init_vel"][:1].to(torch.float64)
        t = times.clamp(max=mp.t0 + mp.duration)
        traj = mp.trajectory(mean, t, **_boundary_values(mp, init_pos, init_vel))
    return traj.vel[0, :, joint].numpy(), f"mean policy of {run_dir} (iteration {ckpt.get('iteration')})"


def velocity_profiles(s: dict, runs=None) -> dict:
    """Joint velocity profiles ``{mp: {"times", "vel", "source"}}`` over ``[0, duration]``.

    Args:
        s: settings: ``mps``, ``joint`` (1-based, ``joint3`` → index 2), ``duration`` (s),
            ``num_times``, ``profile_source`` (``auto``: checkpoint if present else prior;
            ``checkpoint``; ``prior``), ``profile_algo``, ``prior_std``, ``num_dof``, ``seed``,
            ``init_pos`` (rad, prior only).
        runs: output of :func:`find_runs` (or None).
    """
    joint = int(s["joint"]) - 1
    duration = float(s["duration"])
    times = torch.linspace(0.0, duration, int(s["num_times"]), dtype=torch.float64)
    source = s.get("profile_source", "auto")
    out = {}
    for name in s["mps"]:
        prof = None
        if source in ("auto", "checkpoint") and runs:
            seeds = runs.get((s["profile_algo"], name), {})
            if seeds:
                prof = _profile_from_checkpoint(seeds[min(seeds)], joint, times)
        if prof is None and source == "checkpoint":
            raise RuntimeError(f"no checkpoint of {s['profile_algo']}_{name} found for the velocity profile")
        if prof is None:
            num_dof = int(s["num_dof"])
            mp = make_train_mp(name, num_dof, duration)
            gen = torch.Generator().manual_seed(int(s["seed"]))
            w = float(s["prior_std"]) * torch.randn(1, mp.num_params, generator=gen, dtype=torch.float64)
            init_pos = torch.tensor([s["init_pos"]], dtype=torch.float64)
            init_vel = torch.zeros_like(init_pos)
            traj = mp.trajectory(w, times, **_boundary_values(mp, init_pos, init_vel))
            prof = (traj.vel[0, :, joint].numpy(),
                    f"NOT TRAINED: weights ~ N(0, {s['prior_std']}² I) (the trainer's initial policy), "
                    f"start at rest, trainer's boundary values")
        vel, label = prof
        out[name] = {"times": times.numpy(), "vel": vel, "source": label,
                     "start_vel": float(vel[0]), "end_vel": float(vel[-1])}
    return out


def _plot_profiles(profiles: dict, joint: int, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 1, figsize=(6, 3.8))
    labels = {"bmp": "BMP", "prodmp": "ProDMP", "promp": "ProMP"}
    for name, p in profiles.items():
        ax.plot(p["times"], p["vel"], label=f"{labels.get(name, name)} (end {p['end_vel']:.2g} rad/s)")
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(f"joint {joint} velocity (rad/s)")
    sources = {p["source"] for p in profiles.values()}
    ax.set_title("\n".join(sorted(sources)), fontsize=6)
    ax.legend(fontsize=8)
    return save_figure(fig, path)


def run(cfg, out_dir) -> dict:
    """Run (or re-plot) the sweep and the velocity profiles; writes PNGs, ``box_pushing.csv`` and ``.json``."""
    s = settings(cfg)
    out_dir = Path(s.get("results_dir") or out_dir).resolve()
    sweep_dir = Path(s["sweep_dir"]).resolve() if s.get("sweep_dir") else out_dir / "sweep"
    results: dict = {"sweep_dir": str(sweep_dir)}
    paths = []
    runs = None
    if not s.get("profiles_only", False):
        if not s.get("skip_train", False):
            results["sweep_seconds"] = launch_sweep(s, sweep_dir)
        else:
            check_trainer()
        runs = find_runs(sweep_dir, s["mps"], s["algos"])
        if not runs:
            raise RuntimeError(f"no runs with metrics.csv under {sweep_dir}; run without skip_train=true first")
        curves = learning_curves(runs, s["success_column"])
        returns = learning_curves(runs, s["return_column"])
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 2, figsize=(12, 4))
        rows = []
        for k, ((algo, mp), c) in enumerate(sorted(curves.items())):
            label = f"{mp.upper()} + {algo.upper()} ({c['num_seeds']} seeds)"
            for ax, cc in ((axes[0], c), (axes[1], returns[(algo, mp)])):
                ax.plot(cc["interactions"], cc["mean"], f"C{k}-", label=label)
                ax.fill_between(cc["interactions"], cc["mean"] - cc["std"], cc["mean"] + cc["std"], color=f"C{k}", alpha=0.2)
            r = returns[(algo, mp)]
            for i, (x, m, sd) in enumerate(zip(c["interactions"], c["mean"], c["std"])):
                row = {"algo": algo, "mp": mp, "interactions": float(x), "success_mean": float(m),
                       "success_std": float(sd), "num_seeds": c["num_seeds"]}
                if i < len(r["mean"]):
                    row.update(return_mean=float(r["mean"][i]), return_std=float(r["std"][i]))
                rows.append(row)
            results[f"{algo}_{mp}_final_success"] = float(c["mean"][-1])
            results[f"{algo}_{mp}_final_success_std"] = float(c["std"][-1])
            results[f"{algo}_{mp}_final_return"] = float(r["mean"][-1])
        for ax, col in zip(axes, (s["success_column"], s["return_column"])):
            ax.set_xlabel("environment interactions")
            ax.set_ylabel(col)
            ax.set_title(f"box pushing ({s['task']}), mean ± std over seeds")
            ax.legend(fontsize=7)
        paths.append(save_figure(fig, out_dir / "box_pushing_success.png"))
        paths.append(save_table(out_dir / "box_pushing.csv", rows))
    profiles = velocity_profiles(s, runs)
    paths.append(_plot_profiles(profiles, int(s["joint"]), out_dir / "box_pushing_joint_velocity.png"))
    results["profiles"] = {k: {kk: vv for kk, vv in v.items() if kk not in ("times", "vel")} for k, v in profiles.items()}
    paths.append(save_json(out_dir / "box_pushing.json", results))
    results["profile_arrays"] = profiles
    results["paths"] = [str(p) for p in paths]
    return results


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name=NAME)
def main(cfg) -> None:
    from hydra.core.hydra_config import HydraConfig

    out = run(cfg, HydraConfig.get().runtime.output_dir)
    for key, value in out.items():
        if key.endswith("_final_success"):
            print(f"[{NAME}] {key}: {value:.3f} ± {out[key + '_std']:.3f}")
    for name, p in out["profiles"].items():
        print(f"[{NAME}] {name} joint {cfg.joint} velocity: start {p['start_vel']:.3g}, end {p['end_vel']:.3g} rad/s "
              f"[{p['source']}]")
    report(NAME, out["paths"])


if __name__ == "__main__":
    main()
