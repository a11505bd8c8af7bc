"""Box-pushing collection throughput of ``collector=local|multiprocess|ray`` (erl.collect.collection).

Times ``--batches`` collections of one ``budget=full`` batch (38 envs x 4 episodes = 152 episodes,
15,200 control steps) after one warm-up batch, for the in-process collector (the baseline: one
task whose physics runs on ``--threads`` threads) and for the batch split over ``--threads``
processes or Ray actors of one thread each. Prints interactions/s and the ratio to the baseline.
With ``--replan-every R`` the episodes re-plan every R control steps
(:class:`erl.collect.replanning_env.ReplanningEnv`, stepped through the task's ``step``; shards of
them on the workers), the baseline again the in-process collector of the same episodes.

    python benchmarks/collection_throughput.py --batches 5
    python benchmarks/collection_throughput.py --batches 3 --replan-every 25
"""

from __future__ import annotations

import argparse
import time

import torch

from erl.collect.collection import IterationSeeds, ShardFactory, close_collector, make_collector, shard_sizes, sync_weights
from erl.collect.episodic_env import EpisodicEnv, episodes
from erl.collect.replanning_env import ReplanningEnv, decisions
from erl.nets.policy import WeightSampler, make_policy
from mp import BMP
from tasks.box_pushing import BoxPushingEnv


def _time(kind: str, episodes_per_batch: int, threads: int, batches: int,
          replan_every: int | None = None) -> tuple[float, float]:
    """(seconds per batch, seconds to start the collector)."""
    torch.manual_seed(0)
    mp = BMP(7, 8, 3, duration=BoxPushingEnv.duration, start="pos+vel", end="vel")
    seeds = IterationSeeds(0)
    steps = 1 if replan_every is None else BoxPushingEnv.num_steps // replan_every

    def view(task):  # what a collector steps: one episode per step, or K decisions
        return (EpisodicEnv(task, mp, reset_seed=seeds) if replan_every is None
                else ReplanningEnv(task, mp, replan_every, reset_seed=seeds))

    sampler = WeightSampler(make_policy(view(BoxPushingEnv(batch_size=[1])).observation_spec["context"].shape[-1],
                                        mp.num_params))
    t0 = time.perf_counter()
    if kind == "local":
        env = view(BoxPushingEnv(batch_size=[episodes_per_batch], num_threads=threads))
        collector = make_collector("local", sampler, env=env, steps_per_episode=steps)
    else:
        sizes = shard_sizes(episodes_per_batch, threads)
        shards = [ShardFactory(BoxPushingEnv, mp, sum(sizes[:w]), n, episodes_per_batch, seeds, threads=1,
                               replan_every=replan_every)
                  for w, n in enumerate(sizes)]
        collector = make_collector(kind, sampler, shards=shards, threads_per_worker=1, steps_per_episode=steps)
    gather = episodes if replan_every is None else decisions
    it = iter(collector)
    sync_weights(collector, sampler)
    sampler.observe(next(it))  # warm-up (and, for the workers, their start)
    start = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(batches):
        sync_weights(collector, sampler)
        data = next(it)
        sampler.observe(data)
        gather(data)
    per_batch = (time.perf_counter() - t0) / batches
    close_collector(collector)
    return per_batch, start


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, default=5)
    ap.add_argument("--episodes", type=int, default=152, help="episodes per batch (budget=full: 152)")
    ap.add_argument("--threads", type=int, default=2, help="cores: physics threads in-process, or workers")
    ap.add_argument("--kinds", default="local,multiprocess,ray")
    ap.add_argument("--replan-every", type=int, default=None, help="re-plan every R control steps (default: one plan)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    steps = args.episodes * BoxPushingEnv.num_steps
    rows = []
    for kind in args.kinds.split(","):
        try:
            per_batch, start = _time(kind, args.episodes, args.threads, args.batches, args.replan_every)
        except ImportError as err:
            print(f"{kind}: skipped ({err})")
            continue
        rows.append((kind, per_batch, start))
    base = next((r[1] for r in rows if r[0] == "local"), None)
    print(f"{'collector':<14}{'s/batch':>10}{'interactions/s':>16}{'vs local':>10}{'start s':>10}")
    for kind, per_batch, start in rows:
        ratio = f"{base / per_batch:.2f}" if base else "-"
        print(f"{kind:<14}{per_batch:>10.3f}{steps / per_batch:>16.0f}{ratio:>10}{start:>10.1f}")


if __name__ == "__main__":
    main()
