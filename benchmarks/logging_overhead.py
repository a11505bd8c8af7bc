"""Cost of rollout logging per training iteration, against the time of one iteration.

Per logger (rerun, MCAP, both): the time of ``log_episodes`` for ``--num-episodes`` episodes, of the
``--num-scalars`` training scalars logged every iteration, and the amortised cost per iteration
``scalars + log_episodes / log_every``, printed as a ratio of the reference iteration time (target < 5 %).

The reference is ``--reference-s`` if given; else one ``tasks.BoxPushingEnv(batch_size=[152]).run_episodes``
call when ``tasks.box_pushing`` is importable (whose output is also what gets logged); else 1.0 s with
synthetic box-pushing-shaped episodes. ``--task push-v3`` (any Meta-World task) logs that task's
episodes instead, its arm and objects as meshes, against one ``run_episodes`` call of 16 of them
(a TCE iteration on Meta-World has 16 episodes).

    python benchmarks/logging_overhead.py [--reference-s 1.0] [--log-every 10] [--num-episodes 4] [--repeats 5]
    python benchmarks/logging_overhead.py --task push-v3     # Meta-World: the Sawyer arm's meshes, 400 steps
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the synthetic episodes (no MuJoCo)

import torch  # noqa: E402

from erl.logging import McapLogger, MultiLogger, RerunLogger  # noqa: E402
from episode_fixtures import SYNTHETIC_RENDER, synthetic_episodes  # noqa: E402

SCALARS = ["train/success_rate", "train/return", "train/episode_length", "loss/policy", "loss/critic",
           "loss/entropy", "diag/entropy", "diag/kl_mean", "diag/kl_max", "diag/trust_region_mean",
           "diag/trust_region_cov", "perf/interactions_per_s"]


def metaworld_episodes(env_name: str, num_envs: int):
    """Meta-World episodes (its arm and objects drawn as meshes) of a random walk of the end effector
    and gripper from the start: what ``reference_episodes`` returns, with the task's render spec."""
    from tasks.metaworld import MetaWorldEnv

    env = MetaWorldEnv(env_name, batch_size=[num_envs])
    td = env.reset()
    g = torch.Generator().manual_seed(0)
    T, D = env.num_steps, td["init_pos"].shape[-1]
    pos_des = td["init_pos"][:, None, :] + 0.005 * torch.randn(num_envs, T, D, generator=g).cumsum(1)
    start = time.perf_counter()
    episodes = env.run_episodes(pos_des, torch.zeros_like(pos_des))
    seconds = time.perf_counter() - start
    episodes.update(td.select(*[k for k in td.keys() if k not in episodes.keys()]))
    return (episodes, list(env.body_names), env.render_geoms(), float(env.dt), seconds, f"tasks.MetaWorldEnv({env_name!r})",
            env.render_spec)


def reference_episodes(num_envs: int):
    """(episodes, body_names, geoms, dt, seconds of one run_episodes call or None, source, render spec)."""
    try:
        from tasks.box_pushing import BoxPushingEnv
    except Exception as exc:  # noqa: BLE001 - the task may not exist yet
        episodes, names, geoms = synthetic_episodes(num_envs, 100, 7, 10)
        return (episodes, names, geoms, 0.01, None, f"synthetic (tasks.box_pushing not importable: {exc!r})",
                SYNTHETIC_RENDER)
    env = BoxPushingEnv(batch_size=[num_envs])
    td = env.reset()
    T = env.num_steps
    pos_des = td["init_pos"][:, None, :].expand(-1, T, -1).contiguous()
    vel_des = torch.zeros_like(pos_des)
    start = time.perf_counter()
    episodes = env.run_episodes(pos_des, vel_des)
    seconds = time.perf_counter() - start
    return (episodes, list(env.body_names), env.render_geoms(), float(env.dt), seconds, "tasks.BoxPushingEnv",
            env.render_spec)


def measure(make, episodes, names, geoms, dt, render, args) -> dict:
    N, T, D = episodes["pos_des"].shape
    std = 0.05 * torch.rand(N, T, D)
    with tempfile.TemporaryDirectory() as tmp:
        logger = make(tmp, dt)
        kw = dict(geoms=geoms, body_names=names, pos_std=std, vel_std=std, force=True, render=render)
        logger.log_episodes(0, episodes, **kw)  # warm-up (first-call imports, scene)
        ep_ms, sc_ms = [], []
        for it in range(1, args.repeats + 1):
            t0 = time.perf_counter()
            logger.log_episodes(it * args.log_every, episodes, **kw)
            ep_ms.append(1e3 * (time.perf_counter() - t0))
            t0 = time.perf_counter()
            for name in SCALARS[: args.num_scalars]:
                logger.log_scalar(name, 0.5, step=it)
            sc_ms.append(1e3 * (time.perf_counter() - t0))
        t0 = time.perf_counter()
        logger.close()
        close_ms = 1e3 * (time.perf_counter() - t0)
        size = sum(p.stat().st_size for p in Path(tmp).glob("rollouts*"))
    return {
        "episodes_ms": statistics.median(ep_ms),
        "episodes_min_ms": min(ep_ms),
        "scalars_ms": statistics.median(sc_ms),
        "close_ms": close_ms,
        "bytes_per_logged_iteration": size / (args.repeats + 1),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--reference-s", type=float, default=None, help="time of one training iteration (s)")
    parser.add_argument("--log-every", type=int, default=10, help="logging interval (iterations); default 10")
    parser.add_argument("--num-episodes", type=int, default=4)
    parser.add_argument("--num-envs", type=int, default=None, help="episodes per run_episodes call; default 152 "
                        "(box pushing's batch), 16 for Meta-World")
    parser.add_argument("--task", default="box_pushing", help="box_pushing, or a Meta-World task (push-v3, ...)")
    parser.add_argument("--num-scalars", type=int, default=len(SCALARS))
    parser.add_argument("--repeats", type=int, default=5, help="timed log_episodes calls per logger")
    parser.add_argument("--target", type=float, default=0.05, help="overhead target (fraction)")
    args = parser.parse_args(argv)

    if args.task == "box_pushing":
        episodes, names, geoms, dt, measured, source, render = reference_episodes(args.num_envs or 152)
    else:
        episodes, names, geoms, dt, measured, source, render = metaworld_episodes(args.task, args.num_envs or 16)
    reference = args.reference_s if args.reference_s is not None else (measured if measured is not None else 1.0)
    ref_src = ("--reference-s" if args.reference_s is not None else
               ("one run_episodes call" if measured is not None else "default 1.0 s"))
    N, T, D = episodes["pos_des"].shape
    print(f"episodes: {source}, N={N}, T={T}, D={D}, B={episodes['body_pos'].shape[2] if 'body_pos' in episodes.keys() else 0}")
    print(f"reference iteration: {reference:.3f} s ({ref_src}); log_every={args.log_every}, "
          f"num_episodes={args.num_episodes}, {args.num_scalars} scalars per iteration, torch threads "
          f"{torch.get_num_threads()}")

    ne, le = args.num_episodes, args.log_every
    makers = {
        "rerun": lambda d, dt: RerunLogger(d, le, ne, dt=dt),
        "mcap": lambda d, dt: McapLogger(d, le, ne, dt=dt),
        "rerun+mcap": lambda d, dt: MultiLogger(RerunLogger(d, le, ne, dt=dt), McapLogger(d, le, ne, dt=dt)),
    }
    print(f"\n{'logger':<11} {'log_episodes ms':>16} {'(min)':>8} {'scalars ms/it':>14} {'amortised ms/it':>16} "
          f"{'overhead':>9} {'MB/logged it':>13}")
    worst = 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for name, make in makers.items():
            r = measure(make, episodes, names, geoms, dt, render, args)
            per_it = r["scalars_ms"] + r["episodes_ms"] / args.log_every
            ratio = per_it / (1e3 * reference)
            worst = max(worst, ratio) if name != "rerun+mcap" else worst
            print(f"{name:<11} {r['episodes_ms']:16.1f} {r['episodes_min_ms']:8.1f} {r['scalars_ms']:14.2f} "
                  f"{per_it:16.2f} {100 * ratio:8.2f}% {r['bytes_per_logged_iteration'] / 1e6:13.2f}")
    verdict = "meets" if worst < args.target else "MISSES"
    print(f"\neach logger {verdict} the {100 * args.target:.0f} % target at log_every={args.log_every} "
          f"(worst single logger {100 * worst:.2f} %)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
