"""Joint-velocity violations of executed box-pushing trajectories for algo.kinodynamic=none|penalty|hard.

Trains the same configuration (seed, budget, TCE or BBRL with BMP) once per mode and prints, per
iteration, the share of the batch's executed desired trajectories that exceed the Panda's joint
velocity limits somewhere (``train/vel_violation_rate``: 500 checks per second of each trajectory),
with the train success rate. ``hard`` must read exactly 0 at every iteration. ``--acc`` bounds the
joint accelerations too (``algo.bound_acc=true``: the Panda's datasheet limits) and prints their
violation share (``train/acc_violation_rate``) as well.

    python benchmarks/kinodynamic_modes.py --iterations 10 --budget small [--acc]
    python benchmarks/kinodynamic_modes.py --iterations 329 --budget full --seeds 0 1 2 3   # the sweep's budget
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from erl.run.metrics import read_metrics  # noqa: E402

MODES = ("none", "penalty", "hard")


def run(mode: str, seed: int, args, out: Path) -> list[dict]:
    run_dir = out / f"{mode}_seed{seed}"
    cmd = [sys.executable, "-m", "erl.train", f"algo={args.algo}", "mp=bmp", "task=box_pushing_dense",
           f"budget={args.budget}", f"iterations={args.iterations}", f"seed={seed}", f"algo.kinodynamic={mode}",
           "eval_every=0", "progress=false", f"num_threads={args.threads}", f"task.num_threads={args.threads}",
           f"hydra.run.dir={run_dir}"] + (["algo.bound_acc=true"] if args.acc else [])
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads)}
    res = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"{mode} seed {seed} failed:\n{res.stderr[-3000:]}")
    return read_metrics(run_dir / "metrics.csv")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iterations", type=int, default=10)
    ap.add_argument("--budget", default="small", choices=["small", "full"])
    ap.add_argument("--algo", default="tce", choices=["tce", "bbrl"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None, help="keep the runs here (default: a temporary folder)")
    ap.add_argument("--acc", action="store_true", help="bound the joint accelerations too (algo.bound_acc=true)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp)
        rows = {(m, s): run(m, s, args, out) for m in MODES for s in args.seeds}
    columns = [("vel", "train/vel_violation_rate")] + ([("acc", "train/acc_violation_rate")] if args.acc else [])
    print(f"{args.algo}+BMP, dense box pushing, budget={args.budget}, seeds {args.seeds}: "
          "violation share per iteration (mean over seeds) | train success at the last iteration")
    for mode in MODES:
        success = sum(rows[(mode, s)][-1]["train/success_rate"] for s in args.seeds) / len(args.seeds)
        for name, column in columns:
            per_it = [sum(rows[(mode, s)][i][column] for s in args.seeds) / len(args.seeds)
                      for i in range(args.iterations)]
            print(f"{mode:<8} {name} max {max(per_it):.3f} mean {sum(per_it) / len(per_it):.3f} | success {success:.3f} | "
                  + " ".join(f"{v:.2f}" for v in per_it))
    for name, column in columns:
        hard_max = max(r[column] for s in args.seeds for r in rows[("hard", s)])
        print(f"hard: largest {name} violation share over all iterations and seeds = {hard_max}")


if __name__ == "__main__":
    main()
