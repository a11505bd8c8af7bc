"""Claim 5: box pushing with BMP and ProDMP under BBRL and TCE, and the joint-3 velocity profile.

``python -m erl.experiments.box_pushing size=short|medium|full [skip_train=true]``

1. Launches the sweep ``python -m erl.train -m seed=0,1,2,3 mp=bmp,prodmp algo=bbrl,tce
   task=box_pushing_dense iterations=… hydra.sweep.dir=…`` as a subprocess. ``skip_train=true``
   only redraws the figures and tables from what is on disk: the runs' ``metrics.csv``, the final
   evaluation's CSVs and the stored velocity profiles, which it leaves as they are. Both MPs have 9 basis per DoF in total (``conf/mp/``: BMP 9
   control points, 3 of them fixed by start position/velocity and end velocity 0; ProDMP 8 + goal).
   Runs resume from their checkpoints, and finished runs are skipped, when the command is rerun.
2. Plots the success rate against environment interactions, mean and 95 % bootstrap CI over
   seeds (:mod:`erl.run.curves`), on the interactions all seeds reached, from each run's
   ``metrics.csv``; writes the curves (``box_pushing_curves.csv``) and the success at 1, 3 and 5 M
   interactions (``box_pushing_table.csv``). With ``final_eval_episodes`` (``size=medium``: 256),
   every finished run's checkpoint is evaluated again on that many held-out contexts
   (:mod:`erl.experiments.final_evaluation`; ``box_pushing_final_eval.csv``, per run
   ``box_pushing_final_eval_seeds.csv``): after training, or with ``final_eval=true`` also with
   ``skip_train=true``; ``final_eval=false`` never. With ``published`` (``{csv, panel, methods}``,
   :func:`erl.experiments.published.published_curves`), a paper's curves are drawn dotted beside
   the evaluation success and read at the table's interactions (``box_pushing_published.csv``).
3. Plots the velocity of joint 3 (``joint3``, index 2) over the 2-s episode for both MPs from the
   final checkpoint's **mean policy** on a reset context (``source="checkpoint"``), and stores it
   as ``box_pushing_joint_velocity.csv``, from which ``skip_train=true`` redraws it
   (``profile_source=checkpoint`` computes it again from the checkpoint). Without either (or with
   ``profile_source=prior``), it falls back to weights drawn from the trainer's initial policy,
   ``N(0, init_std² I)``, with the trainer's boundary values; the figure then says so. BMP starts
   and ends at exactly zero velocity by construction; ProDMP's end velocity is not zero.
4. Judges the paper's statements (a)-(e) on these numbers (:mod:`erl.experiments.statements`;
   ``statement_roles`` names the sweep's BBRL, TCE, BMP and ProDMP), into
   ``box_pushing_statements.csv``.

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

from erl.experiments.common import (CONF_DIR, REPO_ROOT, load_json, report, save_figure, save_json,
                                    save_table, settings)
from erl.experiments.final_evaluation import final_evaluation, stored_final_evaluation, wants_final_evaluation
from erl.experiments.published import published_curves, published_value
from erl.experiments.statements import judge, judge_end_velocity
from erl.run.paths import conf_dir

__all__ = ["run", "check_trainer", "sweep_command", "launch_sweep", "find_runs", "finished_runs", "select_runs",
           "NoFinishedRuns", "learning_curves", "curve_rows",
           "success_table", "plot_curves", "velocity_profiles", "save_profiles", "load_profiles", "make_train_mp", "main"]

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
    if not any(str(o).startswith("hydra.sweep.subdir=") for o in cmd):
        # the sweep's runs by their choices alone (its overrides are every run's): the directories
        # a committed sweep was trained in, whatever erl.train's default names add
        cmd.append("hydra.sweep.subdir=${hydra:runtime.choices.algo}_${hydra:runtime.choices.mp}_"
                   "${hydra:runtime.choices.task}/seed_${seed}")
    return cmd


def launch_sweep(s: dict, sweep_dir: Path, command=None, name: str = NAME) -> float:
    """Run the sweep (``command(s, sweep_dir)``, default :func:`sweep_command`) in a subprocess from
    the repository root; returns its wall time in s."""
    check_trainer()
    cmd = (command or sweep_command)(s, sweep_dir)
    print(f"[{name}] launching: {' '.join(cmd)}", flush=True)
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


def finished_runs(runs: dict, iterations: int) -> dict:
    """Only the runs whose ``metrics.csv`` holds all ``iterations`` rows (groups without one drop out)."""
    from erl.run.metrics import read_metrics

    out = {}
    for key, seeds in runs.items():
        done = {seed: d for seed, d in seeds.items() if len(read_metrics(d / "metrics.csv")) >= iterations}
        if done:
            out[key] = done
    return out


class NoFinishedRuns(RuntimeError):
    """``finished_only=true`` and runs exist, but none has reached its iterations yet."""


def select_runs(runs: dict, iterations: int, finished_only: bool, where: Path | str) -> dict:
    """``runs`` (:func:`find_runs`), or only the finished ones; raises :class:`NoFinishedRuns` where runs
    exist but none has finished, ``RuntimeError`` where there are none."""
    chosen = finished_runs(runs, iterations) if finished_only else runs
    if chosen:
        return chosen
    if runs:
        count = sum(len(seeds) for seeds in runs.values())
        raise NoFinishedRuns(f"none of the {count} runs under {where} has reached its {iterations} iterations "
                             "(finished_only=true): nothing to report yet")
    raise RuntimeError(f"no runs with metrics.csv under {where}; run without skip_train=true first")


def learning_curves(runs, column: str, x_column: str = "train/interactions") -> dict:
    """:class:`erl.run.curves.Curve` of ``column`` against ``x_column`` per ``(algo, mp)``.

    Seeds are aligned on the interactions all of them reached (a shorter seed is recorded in
    ``Curve.short_seeds``); NaN cells (iterations without evaluation) are dropped; the band is the
    95 % bootstrap CI of the mean over seeds.
    """
    from erl.run.curves import summarize
    from erl.run.metrics import read_metrics

    out = {}
    for key, seeds in runs.items():
        per_seed = {}
        for seed, run_dir in sorted(seeds.items()):
            rows = read_metrics(run_dir / "metrics.csv")
            if not any(column in r for r in rows):
                raise KeyError(f"{run_dir / 'metrics.csv'} has no column {column!r}; columns: {sorted(rows[0]) if rows else []}")
            per_seed[seed] = ([r[x_column] for r in rows], [r.get(column, math.nan) for r in rows])
        out[key] = summarize(per_seed)
    return out


def curve_rows(curves: dict, column: str) -> list[dict]:
    """One CSV row per (algo, mp, point): mean, CI and every seed's value."""
    rows = []
    for (algo, mp), c in sorted(curves.items()):
        for i, x in enumerate(c.x):
            row = {"algo": algo, "mp": mp, "metric": column, "interactions": int(x), "mean": float(c.mean[i]),
                   "ci95_low": float(c.lo[i]), "ci95_high": float(c.hi[i]), "num_seeds": c.num_seeds}
            row.update({f"seed_{s}": float(c.per_seed[k, i]) for k, s in enumerate(c.seeds)})
            rows.append(row)
    return rows


def success_table(curves: dict, at: list[float]) -> list[dict]:
    """Success (mean and 95 % CI) at the first evaluation at or after each of ``at`` interactions."""
    rows = []
    for (algo, mp), c in sorted(curves.items()):
        for x in at:
            i = c.at(x * (1 - 1e-3))  # 329 iterations make 5,000,800; 4.9992 M counts as 5 M too
            rows.append({"algo": algo, "mp": mp, "target": x, "interactions": None if i is None else int(c.x[i]),
                         "mean": None if i is None else float(c.mean[i]), "ci95_low": None if i is None else float(c.lo[i]),
                         "ci95_high": None if i is None else float(c.hi[i]), "num_seeds": c.num_seeds})
    return rows


def _group_label(algo: str, mp: str, c) -> str:
    from erl.run.curves import ALGO_NAMES, MP_NAMES, format_interactions

    label = f"{MP_NAMES.get(mp, mp)} + {ALGO_NAMES.get(algo, algo.upper())} ({c.num_seeds} seed{'s' * (c.num_seeds != 1)}"
    if c.short_seeds:
        label += "; " + ", ".join(f"seed {s} to {format_interactions(x)}" for s, x in sorted(c.short_seeds.items()))
    return label + ")"


def plot_curves(panels: list[tuple[str, dict]], path: Path, task: str, title: str | None = None,
                published: dict[str, tuple] | None = None) -> Path:
    """One panel per ``(column, curves)``: mean and 95 % bootstrap CI over seeds per (algo, mp);
    ``title`` (default: the box-pushing task's reward) above them. ``published``: ``{method:
    (interactions, values)}`` (:func:`erl.experiments.published.published_curves`), drawn dotted in
    the first panel up to the sweep's reach."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from erl.run.curves import format_interactions

    fig, axes = plt.subplots(1, len(panels), figsize=(6.2 * len(panels), 4.4), squeeze=False)
    keys = sorted({k for _, curves in panels for k in curves})
    style = {k: (f"C{i}", "-" if k[0].startswith("tce") else "--") for i, k in enumerate(keys)}
    for i, (ax, (column, curves)) in enumerate(zip(axes[0], panels)):
        for key, c in sorted(curves.items()):
            color, ls = style[key]
            ax.plot(c.x, c.mean, color=color, ls=ls, label=_group_label(*key, c))
            ax.fill_between(c.x, c.lo, c.hi, color=color, alpha=0.18, lw=0)
        reach = max((float(c.x[-1]) for c in curves.values()), default=0.0)
        for k, (method, (px, py)) in enumerate(sorted((published or {}).items()) if i == 0 else []):
            px, py = np.asarray(px), np.asarray(py)
            ax.plot(px[px <= reach], py[px <= reach], color=f"C{len(keys) + k}", ls=":", lw=1.6,
                    label=f"{method}, published")
        what = {"eval/success_rate": "evaluation success rate (mean policy)",
                "train/success_rate": "training success rate (sampled policy)"}.get(column, column)
        ax.set_ylabel(what.replace("_", " "))
        if column.endswith("success_rate"):
            ax.set_ylim(0, 1)
        ax.set_xlabel("environment interactions")
        ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: format_interactions(v) if v else "0"))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7.5, loc="upper left")
    fig.suptitle(title or f"Box pushing ({task.replace('box_pushing_', '')} reward): mean and 95 % bootstrap CI over seeds")
    fig.tight_layout()
    return save_figure(fig, path)


def make_train_mp(name: str, num_dof: int, duration: float):
    """The MP exactly as ``erl.train`` builds it from ``conf/mp/<name>.yaml``: its group option composed
    as the trainer composes it (also an option that extends another, e.g. ``prodmp_reference``)."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.initialize import get_gh_backup, restore_gh_from_backup
    from hydra.utils import instantiate

    import erl.run.config  # noqa: F401  (registers the schemas the options extend)

    path = TRAIN_CONF / "mp" / f"{name}.yaml"
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist; MP configs: {sorted(p.stem for p in path.parent.glob('*.yaml'))}")
    backup = get_gh_backup()  # inside a running Hydra app (the experiment's): set its state aside
    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(version_base="1.3", config_dir=str(TRAIN_CONF)):
            cfg = compose("config", overrides=[f"mp={name}"]).mp
    finally:
        GlobalHydra.instance().clear()
        restore_gh_from_backup(backup)
    return instantiate(cfg, num_dof=num_dof, duration=cfg.get("duration") or duration)


def _boundary_values(mp, init_pos, init_vel):
    try:
        from erl.episode import start_state_values

        return start_state_values(mp, init_pos, init_vel)
    except ImportError:  # the same rule as erl.episode.start_state_values: start state, end velocity 0
        avail = {"init_pos": init_pos, "init_vel": init_vel, "end_vel": torch.zeros_like(init_vel)}
        return {k: avail[k] for k in mp.required_values}


def _profile_from_checkpoint(run_dir: Path, joint: int, times: torch.Tensor):
    """Joint velocity of the checkpoint's mean policy on the first reset context, or None."""
    try:
        from erl.run.checkpoint import CHECKPOINT_NAME, load_checkpoint
        from erl.run.safe_config import recorded_config
        from erl.nets.policy import MEAN_KEY
        from erl.run.setup import build
    except ImportError:
        return None
    ckpt = load_checkpoint(run_dir)
    if ckpt is None:
        return None
    cfg = recorded_config(ckpt["config"], Path(run_dir) / CHECKPOINT_NAME)  # data, checked before it is built
    parts = build(cfg)
    env, mp, policy = parts.task, parts.mp, parts.policy
    policy.load_state_dict(ckpt["policy"])
    policy.eval()
    with torch.no_grad():
        td = env.reset()
        td = policy(td)
        mean = td[MEAN_KEY][:1].to(torch.float64)
        init_pos, init_vel = td["init_pos"][:1].to(torch.float64), td["init_vel"][:1].to(torch.float64)
        t = times.clamp(max=mp.t0 + mp.duration)
        traj = mp.trajectory(mean, t, **_boundary_values(mp, init_pos, init_vel))
    return traj.vel[0, :, joint].numpy(), _source_label(run_dir, ckpt.get("iteration"))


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


PROFILE_CSV = "box_pushing_joint_velocity.csv"


def save_profiles(profiles: dict, path: Path) -> Path:
    """The velocity profiles as CSV: ``mp, time, velocity, source`` (redrawn without checkpoints)."""
    rows = [{"mp": name, "time": repr(float(t)), "velocity": repr(float(v)), "source": p["source"]}  # full precision
            for name, p in profiles.items() for t, v in zip(p["times"], p["vel"])]
    return save_table(path, rows)


def load_profiles(path: Path) -> dict:
    """Inverse of :func:`save_profiles`."""
    import csv

    out: dict = {}
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            p = out.setdefault(row["mp"], {"times": [], "vel": [], "source": row["source"]})
            p["times"].append(float(row["time"]))
            p["vel"].append(float(row["velocity"]))
    for p in out.values():
        p["times"], p["vel"] = np.array(p["times"]), np.array(p["vel"])
        p["start_vel"], p["end_vel"] = float(p["vel"][0]), float(p["vel"][-1])
    if not out:
        raise ValueError(f"{path} holds no velocity profile rows")
    return out


def _plot_profiles(profiles: dict, joint: int, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from erl.run.curves import MP_NAMES

    fig, ax = plt.subplots(1, 1, figsize=(6.6, 4.2))

    def value(v: float) -> str:
        return "0 exactly" if v == 0.0 else f"{v:.3g} rad/s"

    lines = []
    for k, (name, p) in enumerate(profiles.items()):
        mp = MP_NAMES.get(name, name)
        ax.plot(p["times"], p["vel"], color=f"C{k}", label=mp)
        ax.plot([p["times"][0], p["times"][-1]], [p["start_vel"], p["end_vel"]], "o", color=f"C{k}", ms=4)
        lines.append(f"{mp}: start {value(p['start_vel'])}, end {value(p['end_vel'])}")
    ax.text(0.98, 0.03, "\n".join(lines), transform=ax.transAxes, ha="right", va="bottom", fontsize=8,
            bbox=dict(boxstyle="round", fc="white", ec="0.7", alpha=0.9))
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(f"joint {joint} velocity (rad/s)")
    sources = [f"{MP_NAMES.get(n, n)}: {p['source']}" for n, p in profiles.items()]
    ax.set_title(f"Box pushing: joint {joint} velocity of the desired trajectory\n" + "\n".join(sources), fontsize=8)
    ax.legend(fontsize=8, loc="upper left")
    return save_figure(fig, path)


def _source_label(run_dir: Path, iteration) -> str:
    """``'mean policy of tce_bmp_box_pushing_dense/seed_0 (iteration 329)'``: no absolute paths."""
    return f"mean policy of {run_dir.parent.name}/{run_dir.name} (iteration {iteration})"


def run(cfg, out_dir) -> dict:
    """Run (or re-plot) the sweep and the velocity profiles; writes PNGs, CSVs and ``box_pushing.json``."""
    s = settings(cfg)
    evaluate = wants_final_evaluation(s)  # checked before the sweep starts
    out_dir = Path(s.get("results_dir") or out_dir).resolve()
    sweep_dir = Path(s["sweep_dir"]).resolve() if s.get("sweep_dir") else out_dir / "sweep"
    results: dict = {}
    paths = []
    runs = None
    previous = load_json(out_dir / f"{NAME}.json")  # read before it is rewritten
    if not s.get("profiles_only", False):
        if not s.get("skip_train", False):
            results["sweep_seconds"] = launch_sweep(s, sweep_dir)
        else:
            check_trainer()
        # finished_only: an interim look at a sweep still running
        runs = select_runs(find_runs(sweep_dir, s["mps"], s["algos"]), int(s["iterations"]),
                           bool(s.get("finished_only", False)), sweep_dir)
        if s.get("finished_only", False):
            results["finished_only"] = True
        columns = list(dict.fromkeys([s["success_column"], "train/success_rate"]))
        curves = {col: learning_curves(runs, col) for col in columns}
        published = published_curves(s.get("published"), "published")
        paths.append(plot_curves([(col, curves[col]) for col in columns], out_dir / "box_pushing_success.png", s["task"],
                                 published=published))
        success_rows = curve_rows(curves[columns[0]], columns[0])  # for the curves CSV and the statements
        rows = success_rows + [r for col in columns[1:] for r in curve_rows(curves[col], col)]
        rows += curve_rows(learning_curves(runs, s["return_column"]), s["return_column"])
        paths.append(save_table(out_dir / "box_pushing_curves.csv", rows))
        table = success_table(curves[s["success_column"]], [float(x) for x in s.get("table_at", [1e6, 3e6, 5e6])])
        paths.append(save_table(out_dir / "box_pushing_table.csv", table))
        results["table"] = table
        if published:  # the paper's lines at the table's interactions (None: the figure does not show it there)
            rows = [{"method": method, "interactions": at, "value": published_value(c, at),
                     "source": f"{s['published']['csv']}:{s['published']['panel']}"}
                    for method, c in sorted(published.items()) for at in (float(x) for x in s.get("table_at", [1e6, 3e6, 5e6]))]
            paths.append(save_table(out_dir / "box_pushing_published.csv", rows))
            results["published"] = rows
        for (algo, mp), c in sorted(curves[s["success_column"]].items()):
            results[f"{algo}_{mp}"] = {"final_interactions": float(c.x[-1]), "final_success": float(c.mean[-1]),
                                       "ci95": [float(c.lo[-1]), float(c.hi[-1])], "seeds": c.seeds,
                                       "short_seeds": c.short_seeds}
        if evaluate:
            per_seed, final = final_evaluation({f"{algo}_{mp}": seeds for (algo, mp), seeds in runs.items()}, s)
            if final:
                paths.append(save_table(out_dir / "box_pushing_final_eval_seeds.csv", per_seed))
                paths.append(save_table(out_dir / "box_pushing_final_eval.csv", final))
                results["final_evaluation"] = final
        else:  # what an earlier evaluation wrote, left as it is (the JSON's exact numbers where they are the CSV's)
            _, final = stored_final_evaluation(out_dir, NAME, previous.get("final_evaluation"))
            if final:
                results["final_evaluation"] = final
    stored = out_dir / PROFILE_CSV
    if s.get("skip_train", False) and stored.exists() and s.get("profile_source", "auto") == "auto":
        profiles = load_profiles(stored)  # a redraw: profile_source=checkpoint computes them again
    else:
        profiles = velocity_profiles(s, runs)
        paths.append(save_profiles(profiles, stored))
    paths.append(_plot_profiles(profiles, int(s["joint"]), out_dir / "box_pushing_joint_velocity.png"))
    results["profiles"] = {k: {kk: vv for kk, vv in v.items() if kk not in ("times", "vel")} for k, v in profiles.items()}
    if s.get("statement_roles") and "table" in results:  # the paper's statements on this sweep's numbers
        roles = dict(s["statement_roles"])
        judged = judge(roles, results["table"], success_rows, results.get("final_evaluation", []))
        velocity = judge_end_velocity(profiles, roles)
        judged += [velocity] if velocity else []
        if judged:
            paths.append(save_table(out_dir / "box_pushing_statements.csv", judged))
            results["statements"] = judged
    paths.append(save_json(out_dir / "box_pushing.json", results))
    results["profile_arrays"] = profiles
    results["paths"] = [str(p) for p in paths]
    return results


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name=NAME)
def main(cfg) -> None:
    from hydra.core.hydra_config import HydraConfig

    out = run(cfg, HydraConfig.get().runtime.output_dir)
    for row in out.get("table", []):
        if row["mean"] is not None:
            print(f"[{NAME}] {row['algo']}+{row['mp']} eval success at {row['interactions']:,} interactions: "
                  f"{row['mean']:.3f} (95 % CI {row['ci95_low']:.3f}-{row['ci95_high']:.3f}, {row['num_seeds']} seeds)")
    for row in out.get("final_evaluation", []):
        print(f"[{NAME}] {row['mode']}: checkpoints evaluated on {row['episodes_per_seed']} contexts each: success "
              f"{row['success_rate']:.3f} [{row['success_ci95_low']:.3f}, {row['success_ci95_high']:.3f}] over "
              f"{row['seeds']} seeds" + "".join(f"; {k.removeprefix('success_rate_')}: {v:.3f}" for k, v in row.items()
                                                if k.startswith("success_rate_")))
    for row in out.get("published", []):
        value = "not shown" if row["value"] is None else f"{row['value']:.3f}"
        print(f"[{NAME}] {row['method']} published ({row['source']}) at {row['interactions']:,.0f} interactions: {value}")
    for row in out.get("statements", []):
        numbers = f"{row['first_mean']:.3g} vs {row['second_mean']:.3g}"
        if "first_ci95_low" in row:
            numbers = (f"{row['first_mean']:.3f} [{row['first_ci95_low']:.3f}, {row['first_ci95_high']:.3f}] vs "
                       f"{row['second_mean']:.3f} [{row['second_ci95_low']:.3f}, {row['second_ci95_high']:.3f}]")
        apart = f", CIs apart from {row['apart_from']:,} on" if row.get("apart_from") else ""
        print(f"[{NAME}] ({row['statement']}) {row['claim']}, {row['where']}: {row['verdict']}; "
              f"{row['first']} vs {row['second']}: {numbers}{apart}")
    for name, p in out["profiles"].items():
        print(f"[{NAME}] {name} joint {cfg.joint} velocity: start {p['start_vel']:.3g}, end {p['end_vel']:.3g} rad/s "
              f"[{p['source']}]")
    report(NAME, out["paths"])


if __name__ == "__main__":
    main()
