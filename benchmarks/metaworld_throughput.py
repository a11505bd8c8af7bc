"""Meta-World episodes per second through erl against a bare loop of the same envs' ``step``.

Three ways to run the same ``N`` episodes of an MT1 task, each in this one process on one thread:

- ``erl``: :class:`erl.collect.episodic_env.EpisodicEnv` over :class:`tasks.metaworld.MetaWorldEnv`
  with the reference ProDMP (``conf/mp/prodmp_metaworld_reference.yaml``): weights → desired
  trajectories → the tracking law → ``env.step`` → the rollout TensorDict, i.e. what a collector
  runs per batch (the policy's sampling excluded);
- ``task``: the task's ``run_episodes`` on those desired trajectories (no MP, no TorchRL env);
- ``bare``: each Meta-World env reset to the same goal variant and stepped with the very actions a
  run applied (replayed open loop, so the same physics), nothing else; once for the ``erl`` run's
  episodes and once for the ``task`` run's, since each path draws its own resets and contacts make
  the per-step cost depend on the episode.

Reported: episodes per CPU second of each (this process's CPU time, ``time.process_time``: the
paths run on one thread, and on a shared host CPU time is far steadier than wall time, which
counts the time other processes hold the core), best of the repeats, and the per-core ratios
``erl / bare`` and ``task / bare``, each against the bare replay of its own episodes (the issue's
goal: ``erl / bare`` ≥ 0.9): the median over the repeats of each repeat's pair, run one right after
the other, with the smallest and largest pair. The same bare replay of the same episodes varies
by tens of per cent between runs on a shared host; a pair's two runs see the same host, so the
median of the pairs is the steadier ratio, the ratio of the best runs the more exposed to one
lucky run. Resets are excluded from all.

Run: ``python3 benchmarks/metaworld_throughput.py [--tasks reach-v3 push-v3] [--episodes 8] [--repeats 3]``
"""

from __future__ import annotations

import argparse
import gc
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from erl.collect.episodic_env import EpisodicEnv  # noqa: E402
from mp.prodmp import ProDMP  # noqa: E402
from tasks.metaworld import MetaWorldEnv  # noqa: E402

TASKS = ("reach-v3", "push-v3", "pick-place-v3", "door-open-v3", "button-press-v3")


def reference_mp(task: MetaWorldEnv) -> ProDMP:
    """The ProDMP of conf/mp/prodmp_metaworld_reference.yaml for ``task``."""
    from omegaconf import OmegaConf

    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "conf", "mp", "prodmp_metaworld_reference.yaml")
    values = {k: v for k, v in OmegaConf.to_container(OmegaConf.load(path)).items() if k != "defaults"}
    return ProDMP(num_dof=task.num_dof, duration=task.duration, **values)


class _timed:
    """CPU seconds of the block in ``.secs``, with Python's garbage collector run before and off
    inside: a collection of another path's garbage would otherwise land in whichever path runs next."""

    def __enter__(self):
        gc.collect()
        gc.disable()
        self.t0 = time.process_time()
        return self

    def __exit__(self, *exc):
        self.secs = time.process_time() - self.t0
        gc.enable()


def erl_run(env: EpisodicEnv, weights: torch.Tensor) -> tuple[float, np.ndarray, np.ndarray]:
    """CPU seconds of one EpisodicEnv step (all N episodes) after a reset, the goal variants it ran
    and its env actions."""
    td = env.reset()
    td["action"] = weights
    with _timed() as clock:
        out = env.step(td)
    rollout = out["next", "rollout"]
    return clock.secs, rollout["variant"].numpy(), rollout["action"].double().numpy()


def task_run(task: MetaWorldEnv, pos_des: torch.Tensor, vel_des: torch.Tensor) -> tuple[float, np.ndarray, np.ndarray]:
    """CPU seconds of ``run_episodes`` from the current reset, the goal variants it ran and its actions."""
    variants = task._variant.copy()
    with _timed() as clock:
        out = task.run_episodes(pos_des, vel_des)
    return clock.secs, variants, out["action"].double().numpy()


def bare_run(task: MetaWorldEnv, variants: np.ndarray, actions: np.ndarray) -> float:
    """CPU seconds of stepping the task's own Meta-World envs with ``actions`` ``[N, T, 4]`` from
    the same resets (the same goal variants)."""
    for env, v in zip(task.envs, variants):
        MetaWorldEnv._reset_one(env, task.variants[v])
    acts = actions.astype(np.float32)
    with _timed() as clock:
        for env, a in zip(task.envs, acts):
            for step in a:
                env.step(step)
    return clock.secs


def measure(name: str, episodes: int, repeats: int, seed: int) -> dict[str, float]:
    """Best-of-``repeats`` episodes per second of the three paths for task ``name``, and the median,
    smallest and largest of the repeats' paired ratios (``erl_ratio``, ``task_ratio``: ``[median,
    min, max]``)."""
    task = MetaWorldEnv(name, batch_size=[episodes], seed=seed)
    mp = reference_mp(task)
    env = EpisodicEnv(task, mp)
    gen = torch.Generator().manual_seed(seed)
    weights = 0.5 * torch.randn(episodes, mp.num_params, generator=gen)
    best = {"erl": np.inf, "task": np.inf, "bare": np.inf, "bare_erl": np.inf}
    pairs: dict[str, list[float]] = {"erl": [], "task": []}
    for _ in range(repeats):
        secs, variants, actions = erl_run(env, weights)
        bare = bare_run(task, variants, actions)
        best["erl"], best["bare_erl"] = min(best["erl"], secs), min(best["bare_erl"], bare)
        pairs["erl"].append(bare / secs)
        # the same kind of desired trajectories for the task and bare paths: the MP's from this reset
        start = task.reset()
        values = {k: start[k] for k in mp.required_values}  # ProDMP: init_pos, init_vel
        traj = mp.trajectory(weights, task.control_times, **values)
        secs, variants, actions = task_run(task, traj.pos.detach(), traj.vel.detach())
        bare = bare_run(task, variants, actions)
        best["task"], best["bare"] = min(best["task"], secs), min(best["bare"], bare)
        pairs["task"].append(bare / secs)
    env.close()
    out = {k: episodes / v for k, v in best.items()}
    for path, ratios in pairs.items():
        out[f"{path}_ratio"] = [float(np.median(ratios)), min(ratios), max(ratios)]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(TASKS[:2]))
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"{'task':<18} {'erl ep/s':>9} {'its bare':>9} {'erl/bare':>8} {'paired erl/bare':>22} {'task ep/s':>9} "
          f"{'its bare':>9} {'task/bare':>9} {'paired task/bare':>22}")
    for name in args.tasks:
        r = measure(name, args.episodes, args.repeats, args.seed)
        paired = {k: "{:.2f} [{:.2f}, {:.2f}]".format(*r[f"{k}_ratio"]) for k in ("erl", "task")}
        print(f"{name:<18} {r['erl']:>9.2f} {r['bare_erl']:>9.2f} {r['erl'] / r['bare_erl']:>8.2f} {paired['erl']:>22} "
              f"{r['task']:>9.2f} {r['bare']:>9.2f} {r['task'] / r['bare']:>9.2f} {paired['task']:>22}", flush=True)


if __name__ == "__main__":
    main()
