"""Learning curves of a sweep: ``python -m erl.plot <sweep dir> [--metric M] [--out FILE]``.

Finds every ``metrics.csv`` under the directory and groups runs by (task, algorithm, MP) from
the ``config.yaml`` next to it. Each task gets its own panel and each (algorithm, MP) its own
curve: the mean over seeds with its 95 % bootstrap confidence interval (:mod:`erl.run.curves`), on
the interactions every seed of the group reached; a seed that stops earlier is named in the
legend. Writes a PNG (default ``<sweep dir>/<metric>.png``).
"""

from __future__ import annotations

import argparse
import math
from collections import defaultdict
from pathlib import Path

import numpy as np
import yaml

from erl.run.curves import ALGO_NAMES, MP_NAMES, Curve, format_interactions, summarize
from erl.run.metrics import read_metrics

__all__ = ["collect_runs", "group_curves", "plot_sweep", "main"]

_TASK_NAMES = {"BoxPushingEnv": "Box pushing", "ViaPointEnv": "Via point"}
_METRIC_NAMES = {
    "train/success_rate": "training success rate (sampled policy)",
    "eval/success_rate": "evaluation success rate (mean policy)",
    "train/return": "training return (sampled policy)",
    "eval/return": "evaluation return (mean policy)",
}


def _run_label(config: dict) -> tuple[str, str, str]:
    """``(task, algo, mp)`` as the project writes them, e.g. ``("Box pushing (dense)", "TCE", "BMP")``."""
    algo = config.get("algo", {}).get("name", "?")
    mp = config.get("mp", {}).get("_target_", "?").rsplit(".", 1)[-1]
    task = config.get("task", {})
    name = task.get("_target_", "?").rsplit(".", 1)[-1]
    name = _TASK_NAMES.get(name, name)
    if "reward" in task:
        name += f" ({str(task['reward']).replace('_', ' ')} reward)"
    return name, ALGO_NAMES.get(algo, str(algo).upper()), MP_NAMES.get(mp, mp)


def collect_runs(sweep_dir: str | Path, metric: str, x: str = "train/interactions") -> dict:
    """``{(task, algo, mp): {seed: (x [n], y [n])}}`` over the runs under ``sweep_dir``.

    Raises:
        KeyError: if no run has ``metric`` (the message lists the columns there are).
    """
    runs: dict = defaultdict(dict)
    columns: set[str] = set()
    for path in sorted(Path(sweep_dir).rglob("metrics.csv")):
        cfg_path = path.parent / "config.yaml"
        config = yaml.safe_load(cfg_path.read_text()) if cfg_path.exists() else {}
        rows = read_metrics(path)
        columns.update(*(r.keys() for r in rows))
        pts = [(r.get(x, math.nan), r.get(metric, math.nan)) for r in rows]
        pts = [(a, b) for a, b in pts if not (math.isnan(a) or math.isnan(b))]
        if pts:
            seed = config.get("seed", len(runs[_run_label(config)]))
            xs, ys = map(np.asarray, zip(*pts))
            runs[_run_label(config)][seed] = (xs, ys)
    if not runs and columns:
        raise KeyError(f"no run under {sweep_dir} has values of {metric!r} against {x!r}; columns: {sorted(columns)}")
    return dict(runs)


def group_curves(runs: dict) -> dict[tuple[str, str, str], Curve]:
    """One :class:`~erl.run.curves.Curve` (mean, 95 % bootstrap CI) per (task, algo, mp)."""
    return {key: summarize(seeds) for key, seeds in sorted(runs.items())}


def plot_sweep(sweep_dir: str | Path, metric: str = "train/success_rate", out: str | Path | None = None,
               x: str = "train/interactions") -> Path:
    """Draw the sweep's curves of ``metric`` against ``x`` to a PNG and return its path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = collect_runs(sweep_dir, metric, x)
    if not runs:
        raise FileNotFoundError(f"no metrics.csv with columns {x!r} and {metric!r} under {sweep_dir}")
    curves = group_curves(runs)
    tasks = sorted({k[0] for k in curves})
    fig, axes = plt.subplots(1, len(tasks), figsize=(6.4 * len(tasks), 4.5), squeeze=False)
    styles = {k: f"C{i}" for i, k in enumerate(sorted({k[1:] for k in curves}))}  # same colour per (algo, mp)
    for ax, task in zip(axes[0], tasks):
        for (t, algo, mp), c in curves.items():
            if t != task:
                continue
            label = f"{mp} + {algo} ({c.num_seeds} seed{'s' * (c.num_seeds != 1)}"
            if c.short_seeds:
                label += "; " + ", ".join(f"seed {s} to {format_interactions(v)}" for s, v in sorted(c.short_seeds.items()))
            color = styles[(algo, mp)]
            ax.plot(c.x, c.mean, color=color, label=label + ")")
            ax.fill_between(c.x, c.lo, c.hi, color=color, alpha=0.2, lw=0)
        ax.set_title(task)
        ax.set_xlabel("environment interactions" if x == "train/interactions" else x)
        ax.set_ylabel(_METRIC_NAMES.get(metric, metric))
        if metric.endswith("success_rate"):
            ax.set_ylim(0, 1)
        if x == "train/interactions":
            ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: format_interactions(v) if v else "0"))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("mean and 95 % bootstrap CI over seeds", fontsize=10)
    fig.tight_layout()
    out = Path(out) if out else Path(sweep_dir) / (metric.replace("/", "_") + ".png")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="erl-plot", description=__doc__.splitlines()[0])
    parser.add_argument("sweep_dir", help="directory holding the runs (e.g. logs/default)")
    parser.add_argument("--metric", default="train/success_rate", help="column to plot (e.g. eval/success_rate)")
    parser.add_argument("--x", default="train/interactions", help="column of the x axis")
    parser.add_argument("--out", default=None, help="output PNG (default <sweep dir>/<metric>.png)")
    args = parser.parse_args(argv)
    if not Path(args.sweep_dir).is_dir():
        parser.error(f"{args.sweep_dir} is not a directory; pass the directory a sweep wrote its runs to (e.g. logs/default)")
    try:
        print(plot_sweep(args.sweep_dir, args.metric, args.out, args.x))
    except (FileNotFoundError, KeyError, ValueError) as err:
        parser.exit(2, f"erl-plot: error: {err.args[0] if isinstance(err, KeyError) else err}\n")


if __name__ == "__main__":
    main()
