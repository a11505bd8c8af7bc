"""Kinodynamic bounds inside RL: ``algo.kinodynamic=none|penalty|hard`` on box pushing.

``python -m erl.experiments.kinodynamic size=short|medium [skip_train=true]``

1. Launches ``python -m erl.train -m seed=… algo.kinodynamic=none,penalty,hard algo=tce mp=bmp
   task=box_pushing_dense …`` (one run directory per mode and seed, ``<mode>/seed_<k>``; rerunning
   resumes and skips finished runs, as every erl sweep does).
2. Plots, per mode, the share of each iteration's executed trajectories that exceed the Panda's joint
   velocity limits (``train/vel_violation_rate``: erl.train checks the executed desired trajectory
   at 500 points per second) and the success rate against interactions, mean and 95 % bootstrap CI
   over seeds (:mod:`erl.run.curves`); writes the curves (``kinodynamic_curves.csv``) and a summary
   per mode (``kinodynamic_table.csv``: the largest violation share over all iterations and seeds,
   which must be exactly 0 for ``hard``, and the final success).
3. With ``final_eval_episodes`` (``size=medium``: 256), evaluates every finished run's checkpoint
   again on that many held-out contexts (:mod:`erl.experiments.final_evaluation`): the mean policy's
   success with a bootstrap CI over seeds and its share of episodes beyond the limits
   (``kinodynamic_final_eval.csv``, per run ``kinodynamic_final_eval_seeds.csv``); after training,
   or with ``final_eval=true`` also with ``skip_train=true`` (``final_eval=false``: never).

``skip_train=true`` only redraws the figure and tables from what is on disk: the runs'
``metrics.csv`` and the final evaluation's CSVs, which it reads and leaves as they are.
"""

from __future__ import annotations

import sys
from pathlib import Path

import hydra

from erl.experiments.box_pushing import launch_sweep, learning_curves, select_runs
from erl.experiments.common import CONF_DIR, load_json, report, save_figure, save_json, save_table, settings
from erl.experiments.final_evaluation import final_evaluation, stored_final_evaluation, wants_final_evaluation

__all__ = ["run", "sweep_command", "find_runs", "mode_curves", "summary_table", "sweep_modes", "curve_rows", "main"]

NAME = "kinodynamic"
MODE_NAMES = {"none": "none", "penalty": "penalty (loss on velocity control points)",
              "hard": "hard (squashed velocity control points)"}


def sweep_command(s: dict, sweep_dir: Path) -> list[str]:
    """The ``erl.train`` multirun command line: seed first, then the modes."""
    cmd = [sys.executable, "-m", "erl.train", "-m", f"seed={','.join(str(x) for x in s['seeds'])}",
           f"algo.kinodynamic={','.join(s['modes'])}", f"algo={s['algo']}", f"mp={s['mp']}", f"task={s['task']}",
           f"iterations={int(s['iterations'])}", f"hydra.sweep.dir={sweep_dir}",
           "hydra.sweep.subdir=${algo.kinodynamic}/seed_${seed}", f"name={s['run_name']}"]
    if s.get("launcher"):
        cmd.append(f"hydra/launcher={s['launcher']}")
    return cmd + [str(o) for o in (s.get("overrides") or [])]


def find_runs(sweep_dir: Path, modes) -> dict[str, dict[int, Path]]:
    """``{mode: {seed: run dir}}`` of the runs under ``sweep_dir`` that have a ``metrics.csv``."""
    runs: dict[str, dict[int, Path]] = {}
    for mode in modes:
        for metrics in sorted(Path(sweep_dir).glob(f"{mode}/seed_*/metrics.csv")):
            runs.setdefault(mode, {})[int(metrics.parent.name.split("_")[-1])] = metrics.parent
    return runs


def mode_curves(runs: dict, column: str) -> dict:
    """:class:`erl.run.curves.Curve` of ``column`` vs interactions per mode (box pushing's
    :func:`~erl.experiments.box_pushing.learning_curves`, keyed by mode)."""
    return learning_curves(runs, column)


def summary_table(runs: dict, violation_column: str, success: dict) -> list[dict]:
    """Per mode: the largest and the mean violation share over every iteration of every seed, and the
    final success (mean and CI over seeds)."""
    from erl.run.metrics import read_metrics

    rows = []
    for mode, seeds in runs.items():
        values = [r[violation_column] for d in seeds.values() for r in read_metrics(d / "metrics.csv")]
        c = success[mode]
        rows.append({"mode": mode, "seeds": len(seeds), "iterations": len(values) // max(len(seeds), 1),
                     "max_violation_share": max(values), "mean_violation_share": sum(values) / len(values),
                     "final_interactions": int(c.x[-1]), "final_success": float(c.mean[-1]),
                     "final_success_ci95_low": float(c.lo[-1]), "final_success_ci95_high": float(c.hi[-1])})
    return rows


def plot(violations: dict, success: dict, success_column: str, path: Path, s: dict) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from erl.run.curves import format_interactions

    fig, axes = plt.subplots(1, 2, figsize=(12.4, 4.4))
    for ax, curves, label in ((axes[0], violations, "share of executed trajectories beyond the joint velocity limits"),
                              (axes[1], success, {"eval/success_rate": "evaluation success rate (mean policy)",
                                                  "train/success_rate": "training success rate"}.get(success_column,
                                                                                                       success_column))):
        for k, (mode, c) in enumerate(sorted(curves.items())):
            ax.plot(c.x, c.mean, color=f"C{k}", label=f"{MODE_NAMES.get(mode, mode)} ({c.num_seeds} seed"
                    f"{'s' * (c.num_seeds != 1)})")
            ax.fill_between(c.x, c.lo, c.hi, color=f"C{k}", alpha=0.18, lw=0)
        ax.set_ylim(-0.02, 1.02)
        ax.set_ylabel(label, fontsize=9)
        ax.set_xlabel("environment interactions")
        ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: format_interactions(v) if v else "0"))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"{s['algo'].upper()} + {s['mp'].upper()}, {s['task'].replace('_', ' ')}: algo.kinodynamic "
                 "modes, mean and 95 % bootstrap CI over seeds")
    fig.tight_layout()
    return save_figure(fig, path)


def sweep_modes(s: dict, out_dir, command, name: str, modes) -> tuple[Path, dict, dict]:
    """Launch (unless ``skip_train``) a sweep with one directory per mode and seed and find its runs:
    ``(results dir, {mode: {seed: run dir}}, results so far)``."""
    out_dir = Path(s.get("results_dir") or out_dir).resolve()
    sweep_dir = Path(s["sweep_dir"]).resolve() if s.get("sweep_dir") else out_dir / "sweep"
    results: dict = {}
    if not s.get("skip_train", False):
        results["sweep_seconds"] = launch_sweep(s, sweep_dir, command=command, name=name)
    # finished_only: an interim look at a sweep still running
    runs = select_runs(find_runs(sweep_dir, modes), int(s["iterations"]), bool(s.get("finished_only", False)), sweep_dir)
    if s.get("finished_only", False):
        results["finished_only"] = True
    return out_dir, runs, results


def curve_rows(column: str, curves: dict) -> list[dict]:
    """One CSV row per mode and point of ``curves`` (mean and 95 % CI over seeds)."""
    return [{"mode": mode, "metric": column, "interactions": int(x), "mean": float(c.mean[i]),
             "ci95_low": float(c.lo[i]), "ci95_high": float(c.hi[i]), "num_seeds": c.num_seeds}
            for mode, c in sorted(curves.items()) for i, x in enumerate(c.x)]


def run(cfg, out_dir) -> dict:
    """Run (or re-plot) the sweep; writes ``kinodynamic.png``, its CSVs and ``kinodynamic.json``."""
    s = settings(cfg)
    evaluate = wants_final_evaluation(s)  # checked before the sweep starts
    out_dir, runs, results = sweep_modes(s, out_dir, sweep_command, NAME, s["modes"])
    previous = load_json(out_dir / f"{NAME}.json")  # read before it is rewritten
    violations = mode_curves(runs, s["violation_column"])
    success = mode_curves(runs, s["success_column"])
    paths = [plot(violations, success, s["success_column"], out_dir / "kinodynamic.png", s)]
    rows = curve_rows(s["violation_column"], violations) + curve_rows(s["success_column"], success)
    paths.append(save_table(out_dir / "kinodynamic_curves.csv", rows))
    table = summary_table(runs, s["violation_column"], success)
    paths.append(save_table(out_dir / "kinodynamic_table.csv", table))
    if evaluate:
        per_seed, final = final_evaluation(runs, s)
        if final:
            paths.append(save_table(out_dir / "kinodynamic_final_eval_seeds.csv", per_seed))
            paths.append(save_table(out_dir / "kinodynamic_final_eval.csv", final))
    else:  # what an earlier evaluation wrote, left as it is (the JSON's exact numbers where they are the CSV's)
        _, final = stored_final_evaluation(out_dir, NAME, previous.get("final_evaluation"))
    results.update(table=table, final_evaluation=final)
    paths.append(save_json(out_dir / "kinodynamic.json", results))
    results["paths"] = [str(p) for p in paths]
    return results


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name=NAME)
def main(cfg) -> None:
    from hydra.core.hydra_config import HydraConfig

    out = run(cfg, HydraConfig.get().runtime.output_dir)
    for row in out["table"]:
        print(f"[{NAME}] {row['mode']}: violation share max {row['max_violation_share']:.3f} "
              f"mean {row['mean_violation_share']:.3f} over {row['iterations']} iterations x {row['seeds']} seeds; "
              f"final success {row['final_success']:.3f} at {row['final_interactions']:,} interactions")
    for row in out["final_evaluation"]:
        print(f"[{NAME}] {row['mode']}: checkpoints evaluated on {row['episodes_per_seed']} contexts each: success "
              f"{row['success_rate']:.3f} [{row['success_ci95_low']:.3f}, {row['success_ci95_high']:.3f}] over "
              f"{row['seeds']} seeds, mean policy beyond the velocity limits in {row.get('vel_violation_rate', 0):.1%}")
    report(NAME, out["paths"])


if __name__ == "__main__":
    main()
