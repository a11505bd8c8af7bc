"""TCE with BMP and ProDMP beyond box pushing: Meta-World MT1 tasks and hopper jump.

``python -m erl.experiments.task_suite size=short|medium [only=[reach,...]] [skip_train=true]``

For each task of ``tasks`` (``conf/experiments/task_suite.yaml``; ``only`` picks some):

1. Launches its ``python -m erl.train -m seed=… mp=<its MPs> algo=tce_reference task=<task> <its
   overrides>`` sweep into ``<sweep_root>/<task>/runs`` (run directories ``<algo>_<mp>_<task>/seed_<k>``;
   rerunning resumes and skips finished runs). A run's iterations follow from ``interactions`` and
   the task's batch, ``algo.num_envs × algo.episodes_per_env × num_steps`` as the trainer composes
   it (the per-task specialisation included), so every task gets the same budget of interactions.
2. Plots the task's ``metric`` (Meta-World: success rate; hopper jump: the largest torso height)
   against interactions per MP, mean and 95 % bootstrap CI over seeds (:mod:`erl.run.curves`), from
   ``metric_source`` (``eval``: the mean policy every ``eval_every`` iterations; ``train``: the
   sampled plans): ``<task>/task_suite_<task>.png`` and ``..._curves.csv``.
3. With ``final_eval_episodes``, evaluates every finished run's checkpoint again on that many
   held-out contexts (:mod:`erl.experiments.final_evaluation`) and on the task's
   ``final_eval_variants`` (Meta-World: 50 goal variants of another ``variants_seed``):
   ``<task>/task_suite_<task>_final_eval*.csv``.
4. With the task's ``published`` (``{csv, panel, methods}``: curves read off a paper's figure,
   :mod:`erl.experiments.published`), draws them dotted beside the runs and reports each method's
   value at the runs' final interactions (``published_<method>`` in ``task_suite.csv``; empty where
   the figure does not show the line there).

Then one table over the tasks, ``task_suite.csv`` (the final point of each curve and the final
evaluation per task and MP), and ``task_suite.json``. ``skip_train=true`` redraws from disk.
"""

from __future__ import annotations

import math
from pathlib import Path

import hydra

from erl.experiments.box_pushing import (NoFinishedRuns, curve_rows, find_runs, launch_sweep, learning_curves, plot_curves,
                                         select_runs)
from erl.experiments.common import (CONF_DIR, compose_train_config, load_json, report, save_json, save_table,
                                    settings)
from erl.experiments.final_evaluation import final_evaluation, stored_final_evaluation, wants_final_evaluation

__all__ = ["run", "task_settings", "iterations_for", "main"]

NAME = "task_suite"
#: what each metric is called on a figure
METRIC_LABELS = {"success_rate": "success rate", "max_height": "largest torso height (m)"}


def iterations_for(s: dict) -> int:
    """A run's iterations: ``iterations`` if given, else ``ceil(interactions / batch)`` with the batch
    ``algo.num_envs × algo.episodes_per_env × num_steps`` of the trainer's composed config for the
    first algorithm on ``s["task"]`` with ``s["overrides"]`` (its specialisation included).

    Raises:
        ValueError: when neither or both of ``iterations`` and ``interactions`` are set, or either is not
            positive, or the algorithms' batches differ (one iteration count would give them different budgets).
    """
    its, total = s.get("iterations"), s.get("interactions")
    if (its is None) == (total is None):
        raise ValueError(f"set exactly one of iterations and interactions, got iterations={its!r}, "
                         f"interactions={total!r}")
    if its is not None:
        if isinstance(its, bool) or not isinstance(its, int) or its < 1:
            raise ValueError(f"iterations must be a positive integer, got {its!r}")
        return its
    if isinstance(total, bool) or not isinstance(total, (int, float)) or not 0 < total < math.inf:
        raise ValueError(f"interactions must be a positive number, got {total!r}")
    batches = {}
    for algo in s["algos"]:
        cfg = compose_train_config([f"algo={algo}", f"task={s['task']}", *[str(o) for o in s.get("overrides") or []]])
        batches[algo] = int(cfg.algo.num_envs) * int(cfg.algo.episodes_per_env) * int(s["num_steps"])
    if len(set(batches.values())) != 1:
        raise ValueError(f"the algorithms' interactions per iteration differ on {s['task']}: {batches}; run them "
                         "as separate tasks or set iterations")
    return math.ceil(float(total) / next(iter(batches.values())))


def task_settings(s: dict) -> dict[str, dict]:
    """``{task name: settings}``, each the suite's settings with the task's entry over them: its
    ``task``, ``mps``, ``metric``, ``final_eval_variants``, the suite's overrides then its own, its
    sweep directory and its iterations (:func:`iterations_for`).

    ``reverse=true`` gives the tasks last first, each with its seeds, MPs and algorithms reversed, so
    that its sweep's runs come in the reverse of their usual order: a second process started so works
    through the suite from its other end and meets the first at one run: the run lock gives it to one of
    them, and the other's sweep fails, naming the run, once its other runs are done (found finished)."""
    tasks = s["tasks"]
    reverse = s.get("reverse", False)
    if not isinstance(reverse, bool):
        raise ValueError(f"reverse must be true or false, got {reverse!r}")
    only = s.get("only")
    if only is not None:
        unknown = [t for t in only if t not in tasks]
        if unknown or not only:
            raise ValueError(f"only={list(only)!r}: {unknown or 'empty'}; the tasks are {sorted(tasks)}")
    root = Path(s["sweep_root"]) if s.get("sweep_root") else None
    out = {}
    for name, entry in tasks.items():
        if only is not None and name not in only:
            continue
        missing = [k for k in ("task", "num_steps", "mps", "metric") if k not in entry]
        if missing:
            raise ValueError(f"tasks.{name} lacks {missing}; each task needs task, num_steps, mps and metric")
        t = {**s, **entry, "name": name, "overrides": [*(s.get("overrides") or []), *(entry.get("overrides") or [])]}
        t["final_eval_variants"] = dict(entry.get("final_eval_variants") or {})
        t["sweep_dir"] = str(root / name / "runs") if root else None
        t["iterations"] = iterations_for(t)
        if reverse:
            t.update({k: list(reversed(t[k])) for k in ("seeds", "mps", "algos")})
        out[name] = t
    return dict(reversed(out.items())) if reverse else out


def _task_report(t: dict, out_dir: Path, evaluate: bool) -> tuple[dict, list[Path]]:
    """One task's figure, curves and final evaluation; ``(results, paths)``."""
    from erl.experiments.published import published_curves, published_value
    from erl.run.curves import mean_ci

    column = f"{t['metric_source']}/{t['metric']}"
    sweep_dir = Path(t["sweep_dir"]) if t.get("sweep_dir") else out_dir / "sweep"
    runs = select_runs(find_runs(sweep_dir, t["mps"], t["algos"]), int(t["iterations"]),
                       bool(t.get("finished_only", False)), f"{sweep_dir} ({t['name']})")
    curves = learning_curves(runs, column)
    published = published_curves(t.get("published"), f"tasks.{t['name']}.published")
    env_names = [o.split("=", 1)[1] for o in t["overrides"] if str(o).startswith("task.env_name=")]
    label = env_names[-1] if env_names else t["task"]
    paths = [plot_curves([(column, curves)], out_dir / f"{NAME}_{t['name']}.png", t["task"],
                         title=f"{label}: {METRIC_LABELS.get(t['metric'], t['metric'])}, mean and 95 % bootstrap "
                               "CI over seeds", published=published),
             save_table(out_dir / f"{NAME}_{t['name']}_curves.csv", curve_rows(curves, column))]
    results = {"iterations": t["iterations"], "metric": column, "groups": {}}
    for (algo, mp), c in sorted(curves.items()):
        results["groups"][f"{algo}_{mp}"] = {"final_interactions": float(c.x[-1]), "final": float(c.mean[-1]),
                                             "ci95": [float(c.lo[-1]), float(c.hi[-1])], "seeds": c.seeds,
                                             "short_seeds": c.short_seeds}
    if published:  # each published line at the runs' final interactions
        at = max(g["final_interactions"] for g in results["groups"].values())
        results["published"] = {"interactions": at, "source": f"{t['published']['csv']}:{t['published']['panel']}",
                                 "values": {method: published_value(c, at) for method, c in published.items()}}
    name = f"{NAME}_{t['name']}"
    if evaluate:
        per_seed, final = final_evaluation({f"{algo}_{mp}": seeds for (algo, mp), seeds in runs.items()}, t)
        for row in final:  # the metric's CI over seeds, where it is not the success rate (which has one)
            if t["metric"] != "success_rate" and t["metric"] in row:
                mean, lo, hi = mean_ci([r[t["metric"]] for r in per_seed if r["mode"] == row["mode"]])
                row.update({t["metric"]: mean, f"{t['metric']}_ci95_low": lo, f"{t['metric']}_ci95_high": hi})
        if final:
            paths.append(save_table(out_dir / f"{name}_final_eval_seeds.csv", per_seed))
            paths.append(save_table(out_dir / f"{name}_final_eval.csv", final))
    else:  # what an earlier evaluation wrote, read as it is
        per_seed, final = stored_final_evaluation(out_dir, name)
    if final:
        results["final_evaluation"] = final
    return results, paths


def summary_rows(results: dict) -> list[dict]:
    """One row per (task, algo + MP): the curve's last point and the final evaluation's value."""
    rows = []
    for task, r in results.items():
        metric = r["metric"].split("/", 1)[1]
        final = {row["mode"]: row for row in r.get("final_evaluation", [])}
        for mode, g in r["groups"].items():
            row = {"task": task, "mode": mode, "metric": metric, "interactions": int(g["final_interactions"]),
                   "curve": g["final"], "curve_ci95_low": g["ci95"][0], "curve_ci95_high": g["ci95"][1],
                   "seeds": len(g["seeds"])}
            if mode in final:
                f = final[mode]
                key = "success" if metric == "success_rate" else metric
                row.update({"final_eval": f.get(metric), "final_eval_ci95_low": f.get(f"{key}_ci95_low"),
                            "final_eval_ci95_high": f.get(f"{key}_ci95_high")})
                for k, v in f.items():
                    if k.startswith("success_rate_"):  # the variants, e.g. held-out goals
                        row[k] = v
            for method, v in r.get("published", {}).get("values", {}).items():
                row[f"published_{method}"] = v
            rows.append(row)
    return rows


def run(cfg, out_dir) -> dict:
    """Run (or redraw) every task's sweep and report; writes PNGs, CSVs and ``task_suite.json``."""
    s = settings(cfg)
    evaluate = wants_final_evaluation(s)  # checked before any sweep starts
    out_dir = Path(s.get("results_dir") or out_dir).resolve()
    if s.get("sweep_root") is None:
        s["sweep_root"] = str(out_dir / "sweeps")
    tasks = task_settings(s)  # every task checked (and its iterations found) before the first sweep
    results, paths, not_yet = {}, [], []
    for name, t in tasks.items():
        if not s.get("skip_train", False):
            launch_sweep(t, Path(t["sweep_dir"]), name=f"{NAME}/{name}")
        task_out = out_dir / name
        try:
            results[name], task_paths = _task_report(t, task_out, evaluate)
        except NoFinishedRuns as exc:  # finished_only on a task whose runs are all still running
            print(f"{NAME}: {name} not reported: {exc}")
            not_yet.append(name)
            continue
        paths += task_paths
    if not_yet and not results:
        raise NoFinishedRuns(f"no task of {sorted(not_yet)} has a finished run yet (finished_only=true)")
    previous = load_json(out_dir / f"{NAME}.json")
    if s.get("only") is not None or not_yet:  # a subset: the other tasks' results stay as they were
        results = {**{k: v for k, v in previous.get("tasks", {}).items() if k not in results}, **results}
    paths.append(save_table(out_dir / f"{NAME}.csv", summary_rows(results)))
    paths.append(save_json(out_dir / f"{NAME}.json", {"tasks": results}))
    return {"tasks": results, "paths": [str(p) for p in paths]}


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name=NAME)
def main(cfg) -> None:
    from hydra.core.hydra_config import HydraConfig

    out = run(cfg, HydraConfig.get().runtime.output_dir)
    for task, r in out["tasks"].items():
        for mode, g in r["groups"].items():
            print(f"[{NAME}] {task} {mode}: {r['metric']} {g['final']:.3f} at {g['final_interactions']:.3g} interactions")
        pub = r.get("published")
        if pub:
            shown = ", ".join(f"{m} {v:.3f}" if v is not None else f"{m} not shown"
                              for m, v in pub["values"].items())
            print(f"[{NAME}] {task} published at {pub['interactions']:.3g} interactions ({pub['source']}): {shown}")
    report(NAME, [Path(p) for p in out["paths"]])


if __name__ == "__main__":
    main()
