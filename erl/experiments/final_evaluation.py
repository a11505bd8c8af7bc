"""A sweep's finished runs evaluated again from their checkpoints, on many more held-out contexts
than the training's periodic evaluation (:mod:`erl.evaluate`), summarised per mode over seeds."""

from __future__ import annotations

from pathlib import Path
from typing import Any

__all__ = ["final_evaluation", "differences", "wants_final_evaluation", "stored_final_evaluation", "FINAL_KEYS"]

#: what a mode's row holds beside the success rate, where the evaluation reports it
FINAL_KEYS = ("success_rate", "return", "final_pos_error", "final_rot_error", "energy", "jerk", "vel_violation_rate",
              "acc_violation_rate", "max_height")


def wants_final_evaluation(s: dict) -> bool:
    """Whether a report evaluates the checkpoints again: ``final_eval`` true or false, or null (the
    default) for after training but not with ``skip_train=true``, which only redraws from what is
    on disk (the runs' metrics and the final-evaluation CSVs an earlier evaluation wrote).

    Raises:
        ValueError: for a ``final_eval`` that is not true, false or null, or true without
            ``final_eval_episodes``.
    """
    flag = s.get("final_eval")
    if flag is None:
        return not s.get("skip_train", False)
    if not isinstance(flag, bool):
        raise ValueError(f"final_eval must be true, false or null (evaluate after training only), got {flag!r}")
    if flag and not s.get("final_eval_episodes"):
        raise ValueError(f"final_eval=true evaluates the checkpoints on final_eval_episodes contexts each, but "
                         f"final_eval_episodes is {s.get('final_eval_episodes')!r}; pass final_eval_episodes=256 "
                         "(size=medium's) or more")
    return flag


def stored_final_evaluation(out_dir: str | Path, name: str, exact: Any = None) -> tuple[list[dict], list[dict]]:
    """The ``(per-seed rows, per-mode rows)`` an earlier :func:`final_evaluation` left in
    ``<out_dir>/<name>_final_eval_seeds.csv`` and ``<name>_final_eval.csv`` (read, never rewritten);
    ``[]`` for a file that is not there. ``exact``: the per-mode rows a report's JSON holds unrounded,
    used in place of the CSV's where they are its rows (:func:`erl.experiments.common.exact_copy`)."""
    from erl.experiments.common import exact_copy, load_table

    out_dir = Path(out_dir)
    paths = (out_dir / f"{name}_final_eval_seeds.csv", out_dir / f"{name}_final_eval.csv")
    per_seed, per_mode = (load_table(p) if p.exists() else [] for p in paths)
    return per_seed, (exact_copy(exact, per_mode) if per_mode and exact is not None else per_mode)


def final_evaluation(runs: dict, s: dict, overrides: dict | None = None) -> tuple[list[dict], list[dict]]:
    """The finished runs' checkpoints evaluated again (:func:`erl.evaluate.evaluate_run`) on
    ``final_eval_episodes`` held-out contexts each, far more than the training's ``num_eval``:
    ``(per-seed rows, per-mode rows)``, the latter the mean over seeds with a 95 % bootstrap CI of
    the success rate and the means of return, final errors, energy, jerk and the share of episodes
    beyond the joint limits. ``final_eval_variants`` (``{name: [key=value, ...]}``) evaluates each
    checkpoint also on a changed task (the same contexts; e.g. ``task.change=none``: the friction
    change removed) and adds ``success_rate_<name>`` (per mode with its bootstrap CI). Runs whose
    checkpoint is short of ``iterations`` are left out (still training). ``overrides`` (``{mode:
    [key=value, ...]}``) evaluates a mode's runs on a changed task throughout (a baseline trained
    elsewhere, e.g. on the task without the change). ``final_eval_jobs`` > 1 runs that many
    evaluations at once, in processes of one thread each (the same reports as one at a time).
    Each evaluation is stored in its run directory and read from there while the checkpoint is the
    same (:mod:`erl.experiments.evaluation_store`): a relaunched sweep evaluates only new runs."""
    from collections.abc import Mapping, Sequence

    import numpy as np

    from erl.evaluate import check_run, evaluate_runs
    from erl.experiments.evaluation_store import evaluation_key, load_evaluation, store_evaluation
    from erl.run.checkpoint import load_checkpoint
    from erl.run.curves import mean_ci

    episodes = s.get("final_eval_episodes") or 0
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 0:
        raise ValueError(f"final_eval_episodes must be an integer >= 0 (0: no final evaluation), got {episodes!r}")
    if episodes == 0:
        return [], []
    variants = s.get("final_eval_variants") or {}
    if not isinstance(variants, Mapping) or not all(
            isinstance(v, Sequence) and not isinstance(v, str) for v in variants.values()):
        raise ValueError("final_eval_variants must map a name to a list of key=value overrides, e.g. "
                         f"{{without_change: [task.change=none]}}, got {variants!r}")
    jobs = s.get("final_eval_jobs", 1)
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ValueError(f"final_eval_jobs must be an integer >= 1 (evaluations at once), got {jobs!r}")
    # every evaluation first (the finished runs' checkpoints, each on the task and on every variant),
    # then the rows: the evaluations are independent and seeded, so jobs > 1 runs them in processes
    # of one thread each and gives the same reports
    finished = []
    for mode, seeds in sorted(runs.items()):
        for seed, run_dir in sorted(seeds.items()):
            ckpt = load_checkpoint(run_dir)
            if ckpt is not None and ckpt["iteration"] >= int(s["iterations"]):  # else not started, or still training
                check_run(run_dir)  # a crafted or corrupt run stops the evaluation before any work
                finished.append((mode, seed, run_dir, list((overrides or {}).get(mode, ()))))
    calls = [(run_dir, base + list(variant)) for _, _, run_dir, base in finished
             for variant in [[], *variants.values()]]
    # an evaluation stored beside its checkpoint is read, not computed again (erl.experiments.evaluation_store)
    keys = [evaluation_key(d, episodes, o) for d, o in calls]
    stored = [load_evaluation(d, key) for (d, _), key in zip(calls, keys)]
    todo = [i for i, report in enumerate(stored) if report is None]
    computed = evaluate_runs([(calls[i][0], dict(episodes=episodes, overrides=calls[i][1], num_threads=1))
                              for i in todo], jobs) if todo else ()
    for i, report in zip(todo, computed):
        store_evaluation(calls[i][0], keys[i], report)  # each as it is ready: an interrupted report keeps them
        stored[i] = report
    reports = iter(stored)
    per_seed, per_mode = [], []
    for mode in sorted(runs):
        rows = []
        for _, seed, _, _ in (f for f in finished if f[0] == mode):
            report = next(reports)
            lo, hi = report["eval/success_rate_ci95"]
            rows.append({"mode": mode, "seed": seed, "episodes": episodes, "interactions": report["interactions"],
                         **{k: report[f"eval/{k}"] for k in FINAL_KEYS if f"eval/{k}" in report},
                         "success_ci95_low": lo, "success_ci95_high": hi})
            for name in variants:
                rows[-1][f"success_rate_{name}"] = next(reports)["eval/success_rate"]
        if not rows:
            continue
        per_seed += rows
        mean, lo, hi = mean_ci([r["success_rate"] for r in rows])
        row = {"mode": mode, "seeds": len(rows), "episodes_per_seed": episodes,
               "success_rate": mean, "success_ci95_low": lo, "success_ci95_high": hi,
               **{k: float(np.mean([r[k] for r in rows])) for k in FINAL_KEYS[1:] if k in rows[0]}}
        for name in variants:
            mean, lo, hi = mean_ci([r[f"success_rate_{name}"] for r in rows])
            row.update({f"success_rate_{name}": mean, f"success_{name}_ci95_low": lo, f"success_{name}_ci95_high": hi})
        per_mode.append(row)
    return per_seed, per_mode


def differences(per_seed: list[dict], modes: list[str], key: str = "success_rate") -> list[dict]:
    """Each pair of ``modes`` (an earlier one minus a later one) from :func:`final_evaluation`'s
    per-seed rows: the difference of their seeds' mean ``key`` with its 95 % two-sample bootstrap
    interval (:func:`erl.run.curves.difference_ci`; the modes' seeds trained independently)."""
    from erl.run.curves import difference_ci

    values = {m: [r[key] for r in per_seed if r["mode"] == m and key in r] for m in modes}
    rows = []
    for i, mode in enumerate(modes):
        for other in modes[i + 1:]:
            if values[mode] and values[other]:
                diff, lo, hi = difference_ci(values[mode], values[other])
                rows.append({"mode": mode, "minus": other, "key": key, "difference": diff, "ci95_low": lo,
                             "ci95_high": hi, "seeds": len(values[mode]), "seeds_minus": len(values[other])})
    return rows
