"""Replanning vs one-shot plans on box pushing whose friction changes mid-episode.

``python -m erl.experiments.replanning size=short|medium [skip_train=true]``

1. Launches ``python -m erl.train -m seed=… algo.replan_every=null,25 algo=tce mp=bmp
   task=box_pushing_friction_change …`` (run directories ``replan_<R>/seed_<k>``, ``replan_None`` for
   one plan per episode; rerunning resumes and skips finished runs, as every erl sweep does).
2. Plots success against interactions per mode, mean and 95 % bootstrap CI over seeds
   (:mod:`erl.run.curves`): ``success_column`` (the mean policy's evaluation in ``size=medium``) and
   the training success of the sampled plans beside it; writes the curves (``replanning_curves.csv``)
   and the final success per mode (``replanning_table.csv``). ``finished_only=true`` reports only the
   runs that reached ``iterations``, for an interim look at a sweep still running.
   With ``final_eval_episodes`` (``size=medium``: 256), every finished run's checkpoint is evaluated
   again on that many held-out contexts (:mod:`erl.evaluate`; the training evaluated 32):
   ``replanning_final_eval.csv`` per mode (success with a bootstrap CI over seeds, return, final
   errors, energy, jerk) and ``replanning_final_eval_seeds.csv`` per run; ``final_eval_baselines``
   adds runs trained elsewhere, evaluated on this task (``size=medium``: the box-pushing sweep's
   TCE+BMP runs, trained without the change, under ``task.change=friction``). The evaluation runs
   after training, or with ``final_eval=true`` also with ``skip_train=true`` (``final_eval=false``:
   never).
3. Measures the continuity at replanning points on the task itself: episodes of
   :class:`erl.collect.replanning_env.ReplanningEnv` with random weights, for each MP of
   ``continuity_mps``, and the largest ``|plan(t_k) - state(t_k)|`` over positions and velocities of
   every decision, from the measured and from the desired state (float64; ``replanning_continuity.csv``).

``skip_train=true`` only redraws the figure and tables from what is on disk: the runs'
``metrics.csv``, the final evaluation's CSVs and ``replanning_continuity.csv`` (measured only where
it is missing), which it reads and leaves as they are.
"""

from __future__ import annotations

import sys
from pathlib import Path

import hydra
import torch

from erl.experiments.common import (CONF_DIR, compose_train_config, exact_copy, load_json, load_table, report,
                                    save_figure, save_json, save_table, settings)
from erl.experiments.final_evaluation import differences, final_evaluation, stored_final_evaluation, wants_final_evaluation
from erl.experiments.kinodynamic import curve_rows, find_runs, mode_curves, sweep_modes

__all__ = ["run", "sweep_command", "continuity", "summary_table", "main"]

NAME = "replanning"


def _mode(replan_every) -> str:
    return f"replan_{replan_every}"


def _label(mode: str) -> str:
    if not mode.startswith("replan_"):
        return mode.replace("_", " ")  # a baseline of final_eval_baselines
    every = mode.split("_", 1)[1]
    return "one plan per episode" if every == "None" else f"re-plan every {every} steps (measured state)"


def sweep_command(s: dict, sweep_dir: Path) -> list[str]:
    """The ``erl.train`` multirun command line: seed first, then the modes."""
    modes = ",".join("null" if r is None else str(int(r)) for r in s["replan_every"])
    cmd = [sys.executable, "-m", "erl.train", "-m", f"seed={','.join(str(x) for x in s['seeds'])}",
           f"algo.replan_every={modes}", f"algo={s['algo']}", f"mp={s['mp']}", f"task={s['task']}",
           f"iterations={int(s['iterations'])}", f"hydra.sweep.dir={sweep_dir}",
           "hydra.sweep.subdir=replan_${algo.replan_every}/seed_${seed}", f"name={s['run_name']}"]
    if s.get("launcher"):
        cmd.append(f"hydra/launcher={s['launcher']}")
    return cmd + [str(o) for o in (s.get("overrides") or [])]


def continuity(task_name: str, mp_names, replan_every: int = 25, episodes: int = 4, seed: int = 0) -> list[dict]:
    """Largest position and velocity gap between each decision's plan at ``t_k`` and the state it
    started from, over one batch of episodes with random weights, per MP and ``condition_on``."""
    from hydra.utils import instantiate

    from erl.collect.replanning_env import ReplanningEnv

    rows = []
    for mp_name in mp_names:
        cfg = compose_train_config([f"task={task_name}", f"mp={mp_name}"])
        for condition_on in ("measured", "desired"):
            task = instantiate(cfg.task, batch_size=[episodes], seed=seed, num_threads=1)
            mp = instantiate(cfg.mp, num_dof=task.num_dof, duration=cfg.mp.duration or task.duration)
            env = ReplanningEnv(task, mp, replan_every, condition_on)
            gen = torch.Generator().manual_seed(seed)
            td, gaps = env.reset(), {"pos": 0.0, "vel": 0.0}
            for _ in range(env.num_decisions):
                td.set("action", 0.5 * torch.randn(episodes, mp.num_params, generator=gen))
                td = env.step(td)["next"]
                roll = td["rollout"]
                for key in gaps:
                    gap = (roll[f"plan_start_{key}"] - roll[f"start_{key}"]).abs().max().item()
                    gaps[key] = max(gaps[key], gap)
            rows.append({"mp": mp_name, "condition_on": condition_on, "decisions": env.num_decisions,
                         "episodes": episodes, "max_pos_gap": gaps["pos"], "max_vel_gap": gaps["vel"],
                         "dtype": str(roll["plan_start_pos"].dtype).replace("torch.", "")})
    return rows


COLUMN_LABELS = {"eval/success_rate": "evaluation success rate (mean policy)",
                 "train/success_rate": "training success rate (sampled plans)"}


def plot(curves: dict, path: Path, s: dict, final: list[dict] | None = None) -> Path:
    """One panel per column of ``curves`` (``{column: {mode: Curve}}``), success against interactions;
    on the first panel the final evaluation's rows (:func:`final_evaluation`) as a point with its CI
    at the mode's last interactions, a baseline's as a dashed line with its CI band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from erl.run.curves import format_interactions

    fig, axes = plt.subplots(1, len(curves), figsize=(6.2 * len(curves), 4.4), squeeze=False)
    for ax, (column, success) in zip(axes[0], curves.items()):
        colors = {mode: f"C{k}" for k, mode in enumerate(sorted(success))}
        for mode, c in sorted(success.items()):
            ax.plot(c.x, c.mean, color=colors[mode], label=f"{_label(mode)} ({c.num_seeds} seed{'s' * (c.num_seeds != 1)})")
            ax.fill_between(c.x, c.lo, c.hi, color=colors[mode], alpha=0.18, lw=0)
        if final and ax is axes[0][0]:
            end = max(float(c.x[-1]) for c in success.values())
            for row in final:
                err = [[row["success_rate"] - row["success_ci95_low"]], [row["success_ci95_high"] - row["success_rate"]]]
                label = f"{_label(row['mode'])}: checkpoints on {row['episodes_per_seed']} contexts ({row['seeds']} seeds)"
                if row["mode"] in colors:
                    ax.errorbar([end], [row["success_rate"]], yerr=err, fmt="D", color=colors[row["mode"]], ms=5,
                                capsize=3, label=label)
                else:  # a baseline trained elsewhere
                    ax.axhline(row["success_rate"], color="0.3", ls="--", lw=1, label=label)
                    ax.axhspan(row["success_ci95_low"], row["success_ci95_high"], color="0.5", alpha=0.12, lw=0)
        ax.set_ylim(-0.02, 1.02)
        ax.set_ylabel(COLUMN_LABELS.get(column, column), fontsize=9)
        ax.set_xlabel("environment interactions")
        ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: format_interactions(v) if v else "0"))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"{s['algo'].upper()} + {s['mp'].upper()}, {s['task'].replace('_', ' ')}: "
                 "mean and 95 % bootstrap CI over seeds", fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def _final(prefix: str, c) -> dict:
    return {f"{prefix}final_interactions": int(c.x[-1]), f"{prefix}final_success": float(c.mean[-1]),
            f"{prefix}final_success_ci95_low": float(c.lo[-1]), f"{prefix}final_success_ci95_high": float(c.hi[-1])}


def summary_table(curves: dict, success_column: str) -> list[dict]:
    """Per mode: the final success of ``success_column`` (mean and 95 % CI over seeds), and of every
    other column of ``curves`` under its name's prefix (``train_final_success`` for
    ``train/success_rate``)."""
    rows = []
    for mode, c in sorted(curves[success_column].items()):
        row = {"mode": mode, "seeds": c.num_seeds, **_final("", c)}
        for column, other in curves.items():
            if column != success_column and mode in other:
                row.update(_final(column.split("/")[0] + "_", other[mode]))
        rows.append(row)
    return rows


def run(cfg, out_dir) -> dict:
    """Run (or re-plot) the sweep and measure continuity; writes ``replanning.png``, CSVs, JSON.

    The figure and the table hold ``success_column`` and the training success beside it: with
    exploration noise a re-planned episode can correct a sampled plan, the mean policy's cannot
    show that."""
    s = settings(cfg)
    evaluate = wants_final_evaluation(s)  # checked before the sweep starts
    out_dir, runs, results = sweep_modes(s, out_dir, sweep_command, NAME, [_mode(r) for r in s["replan_every"]])
    previous = load_json(out_dir / f"{NAME}.json")  # read before it is rewritten
    columns = list(dict.fromkeys([s["success_column"], "train/success_rate"]))
    curves = {column: mode_curves(runs, column) for column in columns}
    rows = [r for column in columns for r in curve_rows(column, curves[column])]
    paths = [save_table(out_dir / "replanning_curves.csv", rows)]
    table = summary_table(curves, s["success_column"])
    paths.append(save_table(out_dir / "replanning_table.csv", table))
    if evaluate:
        per_seed, final = final_evaluation(runs, s)
        baselines, overrides = {}, {}
        for name, b in (s.get("final_eval_baselines") or {}).items():  # runs trained elsewhere, on this task
            seeds = find_runs(Path(b["runs"]).parent, [Path(b["runs"]).name]).get(Path(b["runs"]).name)
            if not seeds:
                raise FileNotFoundError(f"final_eval_baselines.{name}: no seed_<k> runs under {b['runs']}")
            baselines[name], overrides[name] = seeds, list(b.get("overrides") or [])
        if baselines:
            rows, modes = final_evaluation(baselines, {**s, "final_eval_variants": {}}, overrides)
            per_seed, final = per_seed + rows, final + modes
    else:  # what an earlier evaluation wrote, baselines included, left as it is
        per_seed, final = stored_final_evaluation(out_dir, NAME, previous.get("final_evaluation"))
    paths.insert(0, plot(curves, out_dir / "replanning.png", s, final))
    differences_csv = out_dir / "replanning_final_eval_differences.csv"
    if evaluate and final:
        paths.append(save_table(out_dir / "replanning_final_eval_seeds.csv", per_seed))
        paths.append(save_table(out_dir / "replanning_final_eval.csv", final))
        diffs = differences(per_seed, [row["mode"] for row in final])
        if diffs:
            paths.append(save_table(differences_csv, diffs))
        results["final_differences"] = diffs
    elif final:  # the JSON's exact numbers where they are the CSVs' (6 digits)
        results["final_differences"] = exact_copy(previous.get("final_differences"),
                                                  load_table(differences_csv) if differences_csv.exists() else [])
    continuity_csv = out_dir / "replanning_continuity.csv"
    if s.get("skip_train", False) and continuity_csv.exists():  # a redraw measures nothing
        gaps = previous.get("continuity", load_table(continuity_csv))
    else:
        gaps = continuity(s["task"], s["continuity_mps"])
        paths.append(save_table(continuity_csv, gaps))
    results.update(table=table, continuity=gaps, final_evaluation=final)
    paths.append(save_json(out_dir / "replanning.json", results))
    results["paths"] = [str(p) for p in paths]
    return results


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name=NAME)
def main(cfg) -> None:
    from hydra.core.hydra_config import HydraConfig

    out = run(cfg, HydraConfig.get().runtime.output_dir)
    for row in out["table"]:
        train = f", training success {row['train_final_success']:.3f}" if "train_final_success" in row else ""
        print(f"[{NAME}] {_label(row['mode'])}: final success {row['final_success']:.3f}{train} "
              f"at {row['final_interactions']:,} interactions over {row['seeds']} seeds")
    for row in out["final_evaluation"]:
        print(f"[{NAME}] {_label(row['mode'])}: checkpoints evaluated on {row['episodes_per_seed']} contexts each: "
              f"success {row['success_rate']:.3f} [{row['success_ci95_low']:.3f}, {row['success_ci95_high']:.3f}] "
              f"over {row['seeds']} seeds" + (f", energy {row['energy']:.1f} J, jerk {row['jerk']:.3g}"
                                              if "energy" in row else "")
              + "".join(f"; {k.removeprefix('success_rate_')}: success {v:.3f}" for k, v in row.items()
                        if k.startswith("success_rate_")))
    for row in out.get("final_differences", []):
        print(f"[{NAME}] {_label(row['mode'])} minus {_label(row['minus'])}: success {row['difference']:+.3f} "
              f"[{row['ci95_low']:+.3f}, {row['ci95_high']:+.3f}] (bootstrap over {row['seeds']} and "
              f"{row['seeds_minus']} seeds)")
    for row in out["continuity"]:
        print(f"[{NAME}] continuity {row['mp']} from the {row['condition_on']} state: max gap position "
              f"{row['max_pos_gap']:.2e}, velocity {row['max_vel_gap']:.2e} ({row['dtype']})")
    report(NAME, out["paths"])


if __name__ == "__main__":
    main()
