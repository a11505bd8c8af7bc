"""Learning benchmark on dense box pushing: BMP and ProDMP with TCE and BBRL (not in CI).

Runs every (MP, algorithm, seed) through :func:`erl.train.train` in this process, one after
the other, and reports success rate vs interactions, wall-clock time and interactions/s,
then draws ``<out>/train_success_rate.png`` (and the eval curve) with :mod:`erl.plot`.

Examples::

    python benchmarks/box_pushing_learning.py --iterations 10            # a quick look (~10 min)
    python benchmarks/box_pushing_learning.py --budget full --iterations 1000 --seeds 0 1 2
    python benchmarks/box_pushing_learning.py --mps bmp --algos tce -- algo.policy.init_std=0.3
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hydra import compose, initialize_config_dir  # noqa: E402

import erl.run.config  # noqa: E402,F401
from erl.run.metrics import read_metrics  # noqa: E402
from erl.plot import plot_sweep  # noqa: E402
from erl.train import train  # noqa: E402


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=10)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--mps", nargs="+", default=["bmp", "prodmp"])
    parser.add_argument("--algos", nargs="+", default=["tce", "bbrl"])
    parser.add_argument("--budget", default="small", choices=["small", "full"], help="conf/budget/ preset")
    parser.add_argument("--task", default="box_pushing_dense")
    parser.add_argument("--out", default=str(ROOT / "logs" / "benchmark"))
    parser.add_argument("overrides", nargs="*", help="extra Hydra overrides (after --)")
    args = parser.parse_args(argv)

    results = []
    for mp in args.mps:
        for algo in args.algos:
            for seed in args.seeds:
                overrides = [f"mp={mp}", f"algo={algo}", f"task={args.task}", f"budget={args.budget}",
                             f"iterations={args.iterations}", f"seed={seed}", "progress=false", "logger=csv",
                             "resume=false", *args.overrides]
                with initialize_config_dir(version_base="1.3", config_dir=str(ROOT / "conf")):
                    cfg = compose("config", overrides=overrides)
                run_dir = Path(args.out) / f"{algo}_{mp}_{args.task}" / f"seed_{seed}"
                t0 = time.perf_counter()
                train(cfg, run_dir)
                wall = time.perf_counter() - t0
                rows = read_metrics(run_dir / "metrics.csv")
                last = rows[-1]
                evals = [r for r in rows if r.get("eval/success_rate") == r.get("eval/success_rate")]
                results.append({
                    "run": f"{algo.upper()} + {mp}", "seed": seed, "interactions": int(last["train/interactions"]),
                    "success": last["train/success_rate"], "eval_success": evals[-1]["eval/success_rate"] if evals else float("nan"),
                    "return": last["train/return"], "wall_s": wall,
                    "ips": last["train/interactions"] / wall,
                    "env_ips": sum(r["perf/env_interactions_per_s"] for r in rows) / len(rows),
                })
                r = results[-1]
                print(f"{r['run']:16s} seed {seed}: {r['interactions']} interactions in {wall:.0f} s "
                      f"({r['ips']:.0f}/s overall, {r['env_ips']:.0f}/s in the simulator), "
                      f"success {r['success']:.2f} (eval {r['eval_success']:.2f}), return {r['return']:.1f}", flush=True)

    print("\n| run | seed | interactions | train success | eval success | return | wall (s) | interactions/s | sim interactions/s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in results:
        print(f"| {r['run']} | {r['seed']} | {r['interactions']} | {r['success']:.2f} | {r['eval_success']:.2f} | "
              f"{r['return']:.1f} | {r['wall_s']:.0f} | {r['ips']:.0f} | {r['env_ips']:.0f} |")
    for metric in ("train/success_rate", "eval/success_rate", "train/return"):
        try:
            print(plot_sweep(args.out, metric))
        except FileNotFoundError as err:
            print(err)


if __name__ == "__main__":
    main()
