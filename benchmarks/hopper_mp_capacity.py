"""How high each hopper MP can jump at all: the cross-entropy method on its weights, without RL.

TCE learns a context-dependent Gaussian over MP weights; whether a configuration of the MP can make
the hopper jump is a question before that. This script searches each MP's weight space directly
with the cross-entropy method (Rubinstein 1999): a Gaussian ``N(m, diag(s²))`` over the weights,
``--population`` episodes per generation on the sparse hopper task (each from its own start posture,
drawn as the task draws it), the next ``m, s`` from the ``--elite`` episodes of largest
``max_height``. It starts from ``N(0, I)``, the trainer's initial policy (``init_std: 1``).

The MPs are built as ``erl.train`` builds them (``conf/mp/<name>.yaml`` with the given overrides), so
the arms of ``conf/experiments/task_suite.yaml`` compare directly: ``bmp_hopper`` (7 control points
over the whole 2 s, knots 0.5 s apart), ``bmp_hopper mp.num_basis=13`` (the same 2 s with knots
0.2 s apart), ``bmp_hopper mp.hold_after=0.8`` (7 control points over the first 0.8 s, knots 0.2 s
apart, then held) and ``prodmp_hopper_reference`` (TCE_RL's ProDMP, τ = 0.8 s). The hopper starts 1.5 m up, so a max
height near 1.5 m is no jump.

Run: ``python benchmarks/hopper_mp_capacity.py [--generations 15] [--population 64] [--elite 8]
[--seed 0]``; prints per MP the elite's mean max height per generation and the best episode.
"""

from __future__ import annotations

import argparse
import time

import torch

#: the MPs compared: (label, conf/mp option, its overrides)
ARMS = (("bmp_hopper (2 s)", "bmp_hopper", []),
        ("bmp_hopper num_basis=13", "bmp_hopper", ["mp.num_basis=13"]),
        ("bmp_hopper hold_after=0.8", "bmp_hopper", ["mp.hold_after=0.8"]),
        ("prodmp_hopper_reference", "prodmp_hopper_reference", []))


def build_mp(option: str, overrides: list[str], num_dof: int, duration: float):
    """The MP as erl.train composes and instantiates it."""
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate

    import erl.run.config  # noqa: F401  (registers the schemas the options extend)
    from erl.run.paths import conf_dir

    with initialize_config_dir(version_base="1.3", config_dir=str(conf_dir())):
        cfg = compose("config", overrides=[f"mp={option}", *overrides]).mp
    return instantiate(cfg, num_dof=num_dof, duration=cfg.get("duration") or duration)


def search(option: str, overrides: list[str], generations: int, population: int, elite: int, seed: int) -> dict:
    """The cross-entropy method on one MP's weights; the elite's mean max height per generation."""
    from erl.episode import start_state_values
    from tasks.hopper_jump import HopperJumpSparseEnv

    env = HopperJumpSparseEnv(batch_size=[population], seed=seed, num_threads=1)
    mp = build_mp(option, overrides, env.num_dof, env.duration)
    times = env.control_times.double()
    gen = torch.Generator().manual_seed(seed)
    mean, std = torch.zeros(mp.num_params, dtype=torch.float64), torch.ones(mp.num_params, dtype=torch.float64)
    curve, best = [], float("-inf")
    for _ in range(generations):
        start = env.reset()
        w = mean + std * torch.randn(population, mp.num_params, generator=gen, dtype=torch.float64)
        values = start_state_values(mp, start["init_pos"].double(), start["init_vel"].double())
        traj = mp.trajectory(w, times, **values)
        out = env.run_episodes(traj.pos.float(), traj.vel.float())
        height = out["max_height"].double()
        top = height.topk(elite).indices
        mean, std = w[top].mean(0), w[top].std(0).clamp(min=1e-3)
        curve.append(float(height[top].mean()))
        best = max(best, float(height.max()))
    return {"elite_mean": curve, "best": best}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--generations", type=int, default=15)
    p.add_argument("--population", type=int, default=64)
    p.add_argument("--elite", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    if not 1 < args.elite < args.population:
        raise SystemExit(f"--elite must be in (1, --population = {args.population}), got {args.elite}")
    torch.set_num_threads(1)
    print(f"cross-entropy method, {args.generations} generations x {args.population} episodes, elite {args.elite}, "
          f"from N(0, I), seed {args.seed}; max height in m (the hopper starts at 1.5 m)")
    for label, option, overrides in ARMS:
        t0 = time.perf_counter()
        r = search(option, overrides, args.generations, args.population, args.elite, args.seed)
        marks = " ".join(f"{h:.3f}" for h in r["elite_mean"][:: max(1, args.generations // 5)])
        print(f"{label:28s} elite mean by generation: {marks} ... {r['elite_mean'][-1]:.3f}; best episode "
              f"{r['best']:.3f} ({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
