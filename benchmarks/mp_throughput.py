"""MP throughput: erl vs mp_pytorch on the same sizes, side by side.

Batch 1024 × 7 DoF × 8 basis (+ goal for ProDMP) × 100 time steps over 2 s, float32, CPU.
Times per call for (a) mean position + velocity, (b) full position covariance, (c) the 24
consecutive point-pair marginals TCE uses (MultivariateNormal incl. Cholesky), and the peak memory
each call adds. Every case runs in its own
subprocess so that peak RSS is per case.

Both sides run with PyTorch's ``THP_MEM_ALLOC_ENABLE=1`` (transparent huge pages for large CPU
tensors) unless ``--no-thp``: without it, page-faulting the fresh 2 GB covariance dominates (b)
for both libraries.

It also prints floors measured the same way: filling a fresh tensor of the full covariance's
size (no MP can write (b) faster), filling a fresh tensor of (c)'s factors (no (c) is faster),
and, for scale, PyTorch's LAPACK float64 Cholesky of the 24 × batch pair covariances alone.

Each case is measured ``--rounds`` times (default 2), all cases of one MP once per round, and
its fastest call counts: a drift of this machine's speed then hits both sides of a ratio alike.

Run: ``python benchmarks/mp_throughput.py [--batch 1024] [--repeats 5] [--rounds 2] [--no-thp] [--baseline DIR]``.
mp_pytorch is optional (``pip install -e .[bench]``); without it only erl's numbers print.
``--baseline DIR`` also runs erl from another checkout (e.g. ``git worktree add /tmp/base HEAD``)
and prints its time / ours, to measure a change against the code before it.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

import torch

DOF, BASIS, T, DURATION = 7, 8, 100, 2.0


def _erl_mp(kind: str):
    if kind == "bmp":
        from mp import BMP

        # 8 learned weights per DoF: 11 control points with start pos+vel and end vel fixed
        return BMP(DOF, BASIS + 3, 3, DURATION, start="pos+vel", end="vel")
    if kind == "promp":
        from mp import ProMP

        return ProMP(DOF, BASIS, DURATION)
    from mp import ProDMP

    return ProDMP(DOF, BASIS, DURATION, alpha=10.0, alpha_phase=3.0)


def _inputs(num_params: int, batch: int):
    g = torch.Generator().manual_seed(0)
    mean = torch.randn(batch, num_params, generator=g)
    a = torch.randn(num_params, num_params, generator=g) / num_params**0.5
    tril = torch.linalg.cholesky(a @ a.T + 0.1 * torch.eye(num_params)).expand(batch, -1, -1).contiguous()
    return mean, tril


def _case_erl(kind: str, op: str, batch: int):
    mp = _erl_mp(kind)
    times = torch.linspace(DURATION / T, DURATION, T)
    mean, tril = _inputs(mp.num_params, batch)
    vals = {k: torch.zeros(batch, DOF) for k in mp.required_values}
    pts = torch.arange(0, T, 4)[:25]
    index = torch.stack([pts[:-1], pts[1:]], -1)

    def run():
        dist = mp.distribution(mean, tril, times, **vals)
        if op == "mean":
            return dist.mean, dist.vel_mean
        if op == "cov":
            return dist.cov
        return dist.marginal(index)

    return run


def _case_mpp(kind: str, op: str, batch: int):
    from mp_pytorch.mp import MPFactory

    args = dict(num_basis=BASIS, basis_bandwidth_factor=3, num_basis_outside=0)
    if kind == "prodmp":
        args.update(alpha=10.0, alpha_phase=3.0, dt=DURATION / T, weights_scale=1.0, goal_scale=1.0)
    mp = MPFactory.init_mp(mp_type=kind, mp_args=args, num_dof=DOF, tau=DURATION, dtype=torch.float32)
    times = torch.linspace(DURATION / T, DURATION, T).expand(batch, T)
    mean, tril = _inputs(mp.num_params, batch)
    zeros = torch.zeros(batch, DOF)

    def run():
        mp.reset()
        mp.update_inputs(times=times, params=mean, params_L=tril, init_time=torch.zeros(batch),
                         init_pos=zeros, init_vel=zeros)
        if op == "mean":
            return mp.get_traj_pos(), mp.get_traj_vel()
        if op == "cov":
            return mp.get_traj_pos_cov()
        raise ValueError("mp_pytorch has no point-pair marginals")

    return run


def _case_floor(kind: str, op: str, batch: int):
    """What the machine needs at least, with nothing MP-specific in it:
    ``write``: allocate and fill a fresh tensor of the full covariance's size (the (b) output);
    ``write-pairs``: the same for the 24 × batch 14 × 14 float32 factors (the (c) output);
    ``chol64``: PyTorch's LAPACK Cholesky of the 24 × batch float64 14 × 14 pair covariances
    (float64 because ProDMP's pair covariances are too ill-conditioned for float32)."""
    n_pair = 2 * DOF
    if op == "write":
        n = DOF * T
        return lambda: torch.empty(batch, n, n).fill_(1.0)
    if op == "write-pairs":
        return lambda: torch.empty(batch, 24, n_pair, n_pair).fill_(1.0)
    g = torch.Generator().manual_seed(0)
    a = torch.randn(batch * 24, n_pair, 4 * n_pair, generator=g, dtype=torch.float64)
    spd = a @ a.transpose(-1, -2) + torch.eye(n_pair, dtype=torch.float64)
    return lambda: torch.linalg.cholesky_ex(spd)


def _child(case: str, batch: int, repeats: int) -> None:
    impl, kind, op = case.split(":")
    torch.set_num_threads(torch.get_num_threads())
    make = {"erl": _case_erl, "mpp": _case_mpp, "floor": _case_floor}[impl]
    with torch.no_grad():  # warm up on a tiny batch so that lazily loaded kernels are not counted
        make(kind, op, 4)()
    run = make(kind, op, batch)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with torch.no_grad():
        out = run()
        del out
        peak = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024  # MB (ru_maxrss in KiB)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            out = run()
            times.append(time.perf_counter() - t0)
            del out
    print(json.dumps({"ms": 1000 * min(times), "peak_mb": peak}))


def _run_case(case: str, batch: int, repeats: int, thp: bool, root: str | None = None) -> dict | None:
    env = dict(os.environ, THP_MEM_ALLOC_ENABLE="1" if thp else "0")
    if root is not None:  # import erl's packages from this checkout instead of the installed one
        env["PYTHONPATH"] = os.pathsep.join([os.path.abspath(root), env.get("PYTHONPATH", "")])
    proc = subprocess.run([sys.executable, __file__, "--child", case, "--batch", str(batch), "--repeats", str(repeats)],
                          capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or ["?"])[-1]
        return {"error": last}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--repeats", type=int, default=5, help="calls per measurement (the fastest counts)")
    parser.add_argument("--rounds", type=int, default=2, help="measurements per case, interleaved with the others")
    parser.add_argument("--no-thp", action="store_true", help="do not enable THP_MEM_ALLOC_ENABLE")
    parser.add_argument("--baseline", default=None, help="another erl checkout to time side by side")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        _child(args.child, args.batch, args.repeats)
        return
    try:
        import mp_pytorch  # noqa: F401

        have_mpp = True
    except ImportError:
        have_mpp = False
        print("mp_pytorch not installed: printing erl's numbers only (pip install -e .[bench])")
    print(f"batch {args.batch} x {DOF} DoF x {BASIS} basis x {T} steps, float32, {torch.get_num_threads()} threads, "
          f"THP_MEM_ALLOC_ENABLE={0 if args.no_thp else 1}, load average {os.getloadavg()[0]:.2f}")
    if args.baseline and not os.path.isdir(os.path.join(args.baseline, "mp")):
        parser.error(f"--baseline {args.baseline!r} is not an erl checkout (no mp/ folder in it)")
    header = f"{'mp':7s} {'op':8s} {'erl ms':>9s} {'erl MB':>8s} {'mpp ms':>9s} {'mpp MB':>8s} {'mpp/erl':>8s}"
    if args.baseline:
        header += f" {'base ms':>9s} {'base MB':>8s} {'base/erl':>9s}"
    print(header)
    print("-" * len(header))
    results = {}
    ops = ("mean", "cov", "pairs")

    def best(a: dict | None, b: dict | None) -> dict | None:
        """The faster of two measurements of one case (an error only if both failed)."""
        if a is None or "error" in a:
            return b if b is not None else a
        if b is None or "error" in b:
            return a
        return {"ms": min(a["ms"], b["ms"]), "peak_mb": max(a["peak_mb"], b["peak_mb"])}

    for kind in ("bmp", "promp", "prodmp"):
        # every case of this MP once per round, rounds one after the other: a drift of the
        # machine's speed then hits both sides of each ratio alike
        got: dict[tuple[str, str], dict | None] = {}
        for _ in range(args.rounds):
            for op in ops:
                cases = [("erl", f"erl:{kind}:{op}", None)]
                if args.baseline:
                    cases.append(("base", f"erl:{kind}:{op}", args.baseline))
                if have_mpp and kind != "bmp" and op in ("mean", "cov"):
                    cases.append(("mpp", f"mpp:{kind}:{op}", None))
                for who, case, root in cases:
                    got[(who, op)] = best(got.get((who, op)), _run_case(case, args.batch, args.repeats, not args.no_thp, root))
        for op in ops:
            ours, base, theirs = got[("erl", op)], got.get(("base", op)), got.get(("mpp", op))
            results[(kind, op)] = ours
            if "error" in ours:
                print(f"{kind:7s} {op:8s} error: {ours['error']}")
                continue
            line = f"{kind:7s} {op:8s} {ours['ms']:9.2f} {ours['peak_mb']:8.1f}"
            if theirs and "error" not in theirs:
                line += f" {theirs['ms']:9.2f} {theirs['peak_mb']:8.1f} {theirs['ms'] / ours['ms']:8.2f}x"
            elif theirs:
                line += f"  mp_pytorch error: {theirs['error']}"
            elif args.baseline:
                line += " " * 37
            if base and "error" not in base:
                line += f" {base['ms']:9.2f} {base['peak_mb']:8.1f} {base['ms'] / ours['ms']:8.2f}x"
            elif base:
                line += f"  baseline error: {base['error']}"
            print(line)
    floors: dict[str, dict | None] = {}
    for _ in range(args.rounds):
        for op in ("write", "write-pairs", "chol64"):
            floors[op] = best(floors.get(op), _run_case(f"floor:-:{op}", args.batch, args.repeats, not args.no_thp))
    if all("error" not in f for f in floors.values()):
        print(f"floors: filling a fresh {args.batch}x{DOF * T}x{DOF * T} float32 tensor {floors['write']['ms']:.1f} ms "
              f"(no (b) is faster); a fresh {args.batch}x24x14x14 one {floors['write-pairs']['ms']:.1f} ms (no (c) is "
              f"faster); PyTorch's LAPACK float64 Cholesky of {24 * args.batch} 14x14 matrices alone "
              f"{floors['chol64']['ms']:.1f} ms")
    print()
    for kind in ("bmp", "promp", "prodmp"):
        cov, pairs = (results.get((kind, op)) for op in ("cov", "pairs"))
        if cov and pairs and "error" not in cov and "error" not in pairs:
            print(f"{kind}: (b) full covariance / (c) pair marginals = {cov['ms'] / pairs['ms']:.1f}x (target >= 20x); "
                  f"(c) peak {pairs['peak_mb']:.1f} MB (target well under 100 MB)")


if __name__ == "__main__":
    main()
