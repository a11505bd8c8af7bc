"""Fuzz the MPs at benchmark size: ``python benchmarks/fuzz_mp.py [--sets 1000] [--seed 0]``.

Runs tests/reliability/fuzz_mp.py's random parameter sets (weights from 1e-6 to 1e12 and, 1 set in 4, beyond the dtype's range, noise
from 1e-6 to 1, factors with diagonals down to 1e-4) for every MP and dtype, and prints how many
operations ran, how many raised a named ValueError (by message), and every failure: a silent
NaN/inf, a raw exception, or a float32 likelihood more than 1 % off float64. Exits 1 on any failure.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "reliability"))
from fuzz_mp import KINDS, fuzz  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sets", type=int, default=1000, help="parameter sets per MP and dtype")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    bad = 0
    for kind in KINDS:
        for dtype in (torch.float32, torch.float64):
            t0 = time.perf_counter()
            out = fuzz(kind, dtype, args.sets, args.seed)
            ok = sum(v for k, v in out["counts"].items() if k.endswith(": ok"))
            named = sum(v for k, v in out["counts"].items() if not k.endswith(": ok"))
            print(f"{kind:7s} {str(dtype):14s} {args.sets} sets: {ok} operations finite, {named} named errors, "
                  f"{len(out['failures'])} failures ({time.perf_counter() - t0:.0f} s)")
            for key, n in sorted(out["counts"].items()):
                if not key.endswith(": ok"):
                    print(f"    {n:5d} x {key}")
            for line in out["failures"][:10]:
                print(f"    FAIL {line}")
            bad += len(out["failures"])
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
