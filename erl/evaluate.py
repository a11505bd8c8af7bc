"""Evaluate a trained run's checkpoint: its mean policy on held-out contexts, optionally on a changed task.

``python -m erl.evaluate RUN_DIR [--episodes 256] [--set task.change=mass ...] [--rrd FILE] [--json FILE]``
(``RUN_DIR`` may be a sweep's directory: every run below it (``--jobs N`` at once), one line and one table row each, and
per group of seeds (the runs' parent directories) the mean success with a bootstrap CI over them,
and for each pair of groups the difference of their success with a two-sample bootstrap CI)

The run's checkpoint holds its resolved config and the policy (with its input normaliser). The
evaluation rebuilds the task, MP and policy from that config as :func:`erl.run.setup.build` does, with
``--set key=value`` overrides of keys the config has (e.g. ``task.change=mass`` to evaluate a policy
trained on ``box_pushing_dense`` under a mid-episode mass change, or ``algo.replan_every=25`` ...
only where the policy was trained with that input), and runs ``--episodes`` episodes of the mean
policy from the contexts of ``seed + EVAL_SEED_OFFSET + --seed-offset`` (``--seed-offset 0``: the
training's own evaluation contexts, so the first ``num_eval`` episodes are those of its evaluations).
It reports the success rate with a 95 % Wilson interval, the mean return and the task's per-episode
values (final errors, energy, jerk, ...) and, where the task has joint limits (or ``algo.max_vel``),
the share of episodes whose executed desired trajectory exceeds them (checked as the trainer does), as JSON (``--json``, default ``RUN_DIR/eval/eval.json``),
and with ``--rrd`` / ``--mcap`` writes the first ``--log-episodes`` episodes for the rerun viewer /
Foxglove (``erl.replay`` reads both).

A run's checkpoint gives the run's last logged evaluation exactly, re-planned or not (runs trained
before the trainer merged an iteration's decision inputs into the normaliser ahead of its evaluation,
``docs/results/replanning_medium``, can differ from theirs by an episode or two).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any, Iterator, Sequence

import torch
from tensordict import TensorDict

from erl.algos.kinodynamic import acceleration_violations, decision_violations, velocity_violations
from erl.collect.episodic_env import EpisodicEnv, episodes
from erl.collect.replanning_env import ReplanningEnv, decisions
from erl.episode import WEIGHTS_KEY, start_state_values
from erl.nets.policy import MEAN_KEY, SCALE_TRIL_KEY

__all__ = ["evaluate", "evaluation_batch", "evaluation_episodes", "episode_metrics", "violation_rates", "log_episode_batch",
           "EPISODE_STATS", "evaluate_run", "evaluate_runs", "check_run", "apply_overrides", "run_dirs", "seed_groups",
           "group_differences", "wilson_interval", "main"]

#: the tasks' per-episode values averaged into the metrics where a task gives them
EPISODE_STATS = ("final_pos_error", "final_rot_error", "via_error", "final_vel", "energy", "jerk", "max_height",
                 "goal_dist", "contact_dist")


def violation_rates(mp, rows: TensorDict, num_episodes: int, max_vel: torch.Tensor | list[float] | None,
                    max_acc: torch.Tensor | list[float] | None = None, weight_map=None, decision_mps=None,
                    interval: float | None = None, decision_key: str = "decision") -> dict[str, float]:
    """``{"vel" | "acc": share}``: the share of the ``num_episodes`` episodes whose executed desired
    trajectory exceeds the limits somewhere (dense check, :func:`erl.algos.kinodynamic.velocity_violations`),
    from ``rows`` (episodes, or with ``decision_mps`` re-planned decisions, each over its ``interval``
    s); the executed weights are ``weight_map``'s of the rows' (``algo.kinodynamic=hard``)."""
    out = {}
    for name, check, limit in (("vel", velocity_violations, max_vel), ("acc", acceleration_violations, max_acc)):
        if limit is None:
            continue
        limit = torch.as_tensor(limit, dtype=torch.float64, device=rows.device)
        if decision_mps is not None:  # each decision's plan over its interval
            bad = decision_violations(check, decision_mps, rows[WEIGHTS_KEY], rows["init_pos"], rows["init_vel"],
                                      rows[decision_key], limit, interval, weight_map)
            out[name] = bad.reshape(num_episodes, -1).any(-1).float().mean().item()
        else:
            executed = rows[WEIGHTS_KEY]
            if weight_map is not None:
                executed = weight_map(executed, rows["init_pos"], rows["init_vel"])
            out[name] = check(mp, executed, rows["init_pos"], rows["init_vel"], limit).float().mean().item()
    return out


def evaluation_batch(eval_env: EpisodicEnv | ReplanningEnv, actor, seed: int) -> tuple[TensorDict, TensorDict]:
    """``(rows, episodes)`` of one batch of ``actor``'s episodes from the contexts of ``seed``: for a
    :class:`ReplanningEnv` the rows of decisions and the whole episodes (:func:`decisions`), else the
    episodes twice."""
    eval_env.set_seed(seed)
    with torch.no_grad():
        if isinstance(eval_env, ReplanningEnv):
            return decisions(eval_env.rollout(eval_env.num_decisions, actor, auto_reset=True))
        out = episodes(eval_env.rollout(1, actor, auto_reset=True))
        return out, out


def evaluation_episodes(eval_env: EpisodicEnv | ReplanningEnv, actor, seed: int) -> TensorDict:
    """One batch of whole episodes of ``actor`` (the mean policy) from the contexts of ``seed``."""
    return evaluation_batch(eval_env, actor, seed)[1]


def episode_metrics(out: TensorDict, prefix: str = "eval") -> dict[str, float]:
    """Success rate, mean return and the task's per-episode values (energy, jerk, ...) of ``out``."""
    metrics = {f"{prefix}/success_rate": out["success"].float().mean().item(),
               f"{prefix}/return": out["episode_return"].mean().item()}
    for key in EPISODE_STATS:
        if key in out.keys():
            metrics[f"{prefix}/{key}"] = out[key].float().mean().item()
    return metrics


def evaluate(eval_env: EpisodicEnv | ReplanningEnv, actor, seed: int) -> dict[str, float]:
    """Mean policy on the held-out contexts of the evaluation task (same contexts every call)."""
    return episode_metrics(evaluation_episodes(eval_env, actor, seed))


def log_episode_batch(logger, it: int, batch: TensorDict, task, mp, times, band: bool = True) -> None:
    """Episodes with the MP distribution's ±σ band for loggers that draw them (rerun, mcap); no band
    for ``algo.kinodynamic=hard``, whose executed trajectories are not Gaussian."""
    with torch.no_grad():
        stats = {}
        if band:
            bv = start_state_values(mp, batch["init_pos"], batch["init_vel"])
            dist = mp.distribution(batch[MEAN_KEY], batch[SCALE_TRIL_KEY], times, **bv)
            stats = dict(pos_std=dist.std, vel_std=dist.vel_std, pos_mean=dist.mean, vel_mean=dist.vel_mean)
        caps = task.capabilities  # what the task declares it can draw (tasks.protocol)
        geoms, body_names = (task.render_geoms(), task.body_names) if caps.bodies else (None, None)
        logger.log_episodes(it, batch, geoms=geoms, body_names=body_names,
                            render=task.render_spec if caps.renderable else None, dt=task.dt, **stats)


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (95 % for the default ``z``)."""
    if n <= 0:
        raise ValueError(f"need at least one episode, got n={n}")
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def apply_overrides(config: dict, overrides: Sequence[str]) -> dict:
    """``config`` (a run's resolved config, plain data) with ``key=value`` overrides of its keys (and
    of the constructor arguments of a node with ``_target_``, e.g. ``task.change``), the values read
    as YAML (``0.5``, ``null``, ``[1, 2]``); an unknown key or a missing ``=`` raises ``ValueError``
    naming it and the keys allowed there."""
    import copy

    import yaml

    out = copy.deepcopy(config)
    for item in overrides:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise ValueError(f"an override is key=value (e.g. task.change=mass), got {item!r}")
        node, parts = out, key.split(".")
        for depth, part in enumerate(parts):
            last = depth == len(parts) - 1
            allowed = _allowed_keys(node) if isinstance(node, dict) else []
            if part not in allowed or (not last and not isinstance(node.get(part), dict)):
                where = ".".join(parts[:depth]) or "the config"
                raise ValueError(f"the run's config has no key {key!r} (nothing named {part!r} in {where}; "
                                 f"allowed there: {allowed})")
            if not last:
                node = node[part]
        node[parts[-1]] = yaml.safe_load(text)
    return out


def _allowed_keys(node: dict) -> list[str]:
    """The keys of a config node, and for an instantiated one (``_target_``) also its constructor's
    arguments: a run made before a task gained an option (``change=``) is evaluated with it."""
    import inspect

    keys = set(node)
    target = node.get("_target_")
    if isinstance(target, str):
        from hydra.utils import get_object

        try:
            obj = get_object(target)
            # a class's own __init__: TorchRL's EnvBase metaclass hides it behind (*args, **kwargs)
            params = inspect.signature(obj.__init__ if inspect.isclass(obj) else obj).parameters
        except (ImportError, AttributeError, ValueError, TypeError):
            params = {}
        keys |= {name for name, p in params.items()
                 if name != "self" and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
    return sorted(keys)


def evaluate_run(run_dir: str | Path, episodes: int = 256, overrides: Sequence[str] = (), seed_offset: int = 0,
                 num_threads: int | None = None, rrd: str | Path | None = None, log_episodes: int = 4,
                 mcap: str | Path | None = None) -> dict[str, Any]:
    """Evaluate ``run_dir``'s checkpoint (see the module docstring); returns the report as a dict."""
    from omegaconf import OmegaConf

    import erl.run.config  # noqa: F401  (registers the schemas)
    from erl.nets.policy import WeightSampler
    from erl.run.checkpoint import CHECKPOINT_NAME, load_checkpoint
    from erl.run.devices import torch_threads
    from erl.run.safe_config import recorded_config
    from erl.run.setup import EVAL_SEED_OFFSET, build

    run_dir = _run_dir(run_dir)
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be a positive integer, got {episodes!r}")
    ckpt = load_checkpoint(run_dir, advice=EVALUATE_ADVICE)
    if ckpt is None:
        raise FileNotFoundError(f"{run_dir / CHECKPOINT_NAME} does not exist: evaluate a run directory erl.train "
                                "wrote (it checkpoints every checkpoint_every iterations and at the end)")
    # the recorded config is data: checked against the schemas (targets included) before anything it
    # names is imported, and again with the overrides applied
    source = run_dir / CHECKPOINT_NAME
    recorded = OmegaConf.to_container(recorded_config(ckpt["config"], source), enum_to_str=True)
    config = apply_overrides(recorded, overrides)
    config.update(num_eval=episodes, eval_every=max(int(config.get("eval_every") or 0), 1))
    if num_threads is not None:
        config["num_threads"] = num_threads
    cfg = recorded_config(config, f"{source} with --set {' '.join(overrides)}" if overrides else source)
    torch.set_num_threads(torch_threads(cfg.num_threads)[0])
    parts = build(cfg)
    task, mp, policy = parts.eval_task, parts.mp, parts.policy
    policy.load_state_dict(ckpt["policy"])
    policy.eval()
    # the evaluation task is the training task's class and timing: its limits and decisions' MPs
    env = parts.episodic_env(task)
    seed = int(cfg.seed) + EVAL_SEED_OFFSET + int(seed_offset)
    rows, out = evaluation_batch(env, WeightSampler(policy, deterministic=True), seed)
    rates = violation_rates(mp, rows, episodes, parts.max_vel, parts.max_acc, parts.weight_map, parts.decision_mps,
                            parts.decision_interval)
    successes = int(out["success"].sum())
    lo, hi = wilson_interval(successes, episodes)
    report = {"run_dir": str(run_dir), "iteration": int(ckpt["iteration"]), "interactions": int(ckpt["interactions"]),
              "episodes": episodes, "seed": seed, "overrides": list(overrides), "successes": successes,
              **episode_metrics(out), "eval/success_rate_ci95": [lo, hi],
              **{f"eval/{name}_violation_rate": rate for name, rate in rates.items()}}
    from erl.logging import McapLogger, RerunLogger

    for key, path, cls in (("rrd", rrd, RerunLogger), ("mcap", mcap, McapLogger)):
        if path is None:
            continue
        path = Path(path)
        logger = cls(path.parent, filename=path.name, log_every=1, num_episodes=min(log_episodes, episodes), dt=task.dt)
        log_episode_batch(logger, int(ckpt["iteration"]), out, task, mp, task.control_times, band=False)
        logger.close()
        report[key] = str(path)
    return report


#: what to do about a run whose checkpoint cannot be evaluated (erl.evaluate changes nothing on disk)
EVALUATE_ADVICE = ("evaluate another run, or restore this run's checkpoint (erl.train rewrites it every "
                   "checkpoint_every iterations)")


def check_run(run_dir: str | Path) -> None:
    """Raise what :func:`evaluate_run` would about ``run_dir``'s checkpoint and recorded config,
    without building anything: a missing, corrupt or crafted file, a config its schemas refuse."""
    from erl.run.checkpoint import CHECKPOINT_NAME, load_checkpoint
    from erl.run.safe_config import recorded_config

    run_dir = _run_dir(run_dir)
    ckpt = load_checkpoint(run_dir, advice=EVALUATE_ADVICE)
    if ckpt is None:
        raise FileNotFoundError(f"{run_dir / CHECKPOINT_NAME} does not exist: evaluate a run directory erl.train "
                                "wrote (it checkpoints every checkpoint_every iterations and at the end)")
    recorded_config(ckpt["config"], run_dir / CHECKPOINT_NAME)


def _run_dir(path: str | Path) -> Path:
    """A run directory, also when given as its ``checkpoint.pt``."""
    from erl.run.checkpoint import CHECKPOINT_NAME

    path = Path(path)
    return path.parent if path.name == CHECKPOINT_NAME and not path.is_dir() else path


def evaluate_runs(calls: Sequence[tuple[str | Path, dict[str, Any]]], jobs: int = 1) -> Iterator[dict[str, Any]]:
    """:func:`evaluate_run` ``(run_dir, **kwargs)`` of each ``(run_dir, kwargs)`` in ``calls``, yielded
    in the calls' order as each is ready: ``jobs`` at once in worker processes (joblib; with 1, one
    after another in this process). The evaluations are seeded, so any ``jobs`` gives the same reports."""
    from joblib import Parallel, delayed

    yield from Parallel(n_jobs=jobs, return_as="generator")(delayed(evaluate_run)(d, **kw) for d, kw in calls)


def run_dirs(path: str | Path) -> list[Path]:
    """``path`` itself if it holds a checkpoint, else every run directory below it that does (a
    Hydra sweep's), in path order; raises ``FileNotFoundError`` if there is none."""
    from erl.run.checkpoint import CHECKPOINT_NAME

    path = _run_dir(path)
    if (path / CHECKPOINT_NAME).exists():
        return [path]
    found = sorted(p.parent for p in path.rglob(CHECKPOINT_NAME)) if path.is_dir() else []
    if not found:
        raise FileNotFoundError(f"{path / CHECKPOINT_NAME} does not exist and no run directory below {path} holds "
                                "one: evaluate a run directory erl.train wrote, or a sweep directory of them")
    return found


def _print_report(report: dict) -> None:
    lo, hi = report["eval/success_rate_ci95"]
    print(f"{report['run_dir']} (iteration {report['iteration']}, {report['interactions']:,} interactions): "
          f"success {report['eval/success_rate']:.3f} [{lo:.3f}, {hi:.3f}] over {report['episodes']} episodes, "
          f"return {report['eval/return']:.1f}")
    for key, value in report.items():
        if key.startswith("eval/") and key not in ("eval/success_rate", "eval/return", "eval/success_rate_ci95"):
            print(f"  {key.removeprefix('eval/')}: {value:.4g}")


_PRINTED_PAIRS = 10  # a sweep of many groups: the rest of the pairs only in the table


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="erl-evaluate", description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dir", help="a run directory of erl.train (holding checkpoint.pt), or a sweep directory: "
                                        "every run below it is evaluated")
    parser.add_argument("--episodes", "-n", type=int, default=256, help="episodes of the mean policy (default 256)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a key of the run's config, e.g. task.change=mass (repeatable)")
    parser.add_argument("--seed-offset", type=int, default=0,
                        help="0: the training's evaluation contexts (and more); other values: other contexts")
    parser.add_argument("--threads", type=int, default=None, help="torch and physics threads (default the run's)")
    parser.add_argument("--json", default=None,
                        help="where to write the report (default RUN_DIR/eval/eval.json; a sweep's: a list, and a "
                             "table eval.csv beside it)")
    parser.add_argument("--rrd", default=None, help="also write the first --log-episodes episodes to this .rrd "
                                                    "(one run only)")
    parser.add_argument("--mcap", default=None, help="also write them to this .mcap (Foxglove; one run only)")
    parser.add_argument("--log-episodes", type=int, default=4)
    parser.add_argument("--jobs", "-j", type=int, default=1,
                        help="a sweep's runs evaluated this many at once, in processes (the same reports; default 1)")
    args = parser.parse_args(argv)
    try:
        dirs = run_dirs(args.run_dir)
        if (args.rrd or args.mcap) and len(dirs) > 1:
            raise ValueError(f"--rrd and --mcap write one run's episodes; {args.run_dir} holds {len(dirs)} runs")
        if args.jobs < 1:
            raise ValueError(f"--jobs must be at least 1, got {args.jobs}")
        call = dict(episodes=args.episodes, overrides=args.overrides, seed_offset=args.seed_offset,
                    num_threads=args.threads, rrd=args.rrd, log_episodes=args.log_episodes, mcap=args.mcap)
        for run_dir in dirs:  # every run's file checked here first: a bad one stops the sweep before any work
            check_run(run_dir)
        reports = []
        for report in evaluate_runs([(run_dir, call) for run_dir in dirs], args.jobs):
            reports.append(report)
            _print_report(report)
    except (ValueError, FileNotFoundError, KeyError) as err:
        print(f"erl-evaluate: {err}", file=sys.stderr)
        return 2
    path = Path(args.json) if args.json else Path(args.run_dir) / "eval" / "eval.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(reports[0] if len(reports) == 1 else reports, indent=2) + "\n")
    print(f"wrote {path}")
    if len(reports) > 1:
        from erl.run.tables import save_table

        # the per-run table: the report's values, its CI as two columns (the JSON keeps every digit too)
        rows = [{**{k: v for k, v in r.items() if k not in ("overrides", "eval/success_rate_ci95")},
                 "success_ci95_low": r["eval/success_rate_ci95"][0], "success_ci95_high": r["eval/success_rate_ci95"][1]}
                for r in reports]
        print(f"wrote {save_table(path.with_suffix('.csv'), rows, digits=None)}")
        groups = seed_groups(reports)
        if any(len(g["runs"]) > 1 for g in groups):
            for g in groups:
                print(f"{g['group']}: success {g['success_rate']:.3f} [{g['success_ci95_low']:.3f}, "
                      f"{g['success_ci95_high']:.3f}] over {len(g['runs'])} runs (mean, bootstrap CI over runs)")
            grouped = save_table(path.with_name(path.stem + "_groups.csv"),
                                 [{**g, "runs": len(g["runs"])} for g in groups], digits=None)
            print(f"wrote {grouped}")
            pairs = group_differences(reports)
            for p in pairs[:_PRINTED_PAIRS]:
                print(f"{p['group']} minus {p['minus']}: success {p['success_difference']:+.3f} "
                      f"[{p['ci95_low']:+.3f}, {p['ci95_high']:+.3f}] (two-sample bootstrap over runs)")
            if pairs:
                more = len(pairs) - _PRINTED_PAIRS
                table = save_table(path.with_name(path.stem + "_differences.csv"), pairs, digits=None)
                print(f"wrote {table}" + (f" ({more} more pairs there)" if more > 0 else ""))
    return 0


def seed_groups(reports: Sequence[dict]) -> list[dict]:
    """The reports grouped by their run directory's parent (a sweep's ``<algo>_<mp>_<task>`` of its
    ``seed_<k>`` runs): per group the mean success with a 95 % bootstrap CI over its runs and the
    mean return, in the reports' order."""
    import numpy as np

    from erl.run.curves import mean_ci

    out = []
    for name, members in _groups(reports).items():
        mean, lo, hi = mean_ci([r["eval/success_rate"] for r in members])
        out.append({"group": name, "runs": [r["run_dir"] for r in members], "success_rate": mean,
                    "success_ci95_low": lo, "success_ci95_high": hi,
                    "return": float(np.mean([r["eval/return"] for r in members]))})
    return out


def group_differences(reports: Sequence[dict]) -> list[dict]:
    """Each pair of :func:`seed_groups`' groups (an earlier one minus a later one, in the reports'
    order): the difference of their mean success with the 95 % two-sample bootstrap interval over
    their runs (:func:`erl.run.curves.difference_ci`); an interval without 0 is a difference the
    seeds' spread does not explain."""
    from erl.run.curves import difference_ci

    groups = list(_groups(reports).items())
    rows = []
    for i, (name, members) in enumerate(groups):
        for other, others in groups[i + 1:]:
            diff, lo, hi = difference_ci([r["eval/success_rate"] for r in members],
                                         [r["eval/success_rate"] for r in others])
            rows.append({"group": name, "minus": other, "success_difference": diff, "ci95_low": lo, "ci95_high": hi,
                         "runs": len(members), "runs_minus": len(others)})
    return rows


def _groups(reports: Sequence[dict]) -> dict[str, list[dict]]:
    """The reports by their run directory's parent, in the reports' order."""
    groups: dict[str, list[dict]] = {}
    for r in reports:
        groups.setdefault(Path(r["run_dir"]).parent.name or str(Path(r["run_dir"]).parent), []).append(r)
    return groups


if __name__ == "__main__":
    sys.exit(main())
