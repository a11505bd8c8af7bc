"""Success rate of Meta-World's bundled scripted policies on the envs of erl's adapter.

A check of the MuJoCo-4 weld fix in tasks.metaworld: each task's scripted policy
(``metaworld.policies.ENV_POLICY_MAP``) drives the adapter's envs (``MetaWorldEnv.envs``) after a
seeded reset, one goal variant per episode, for Meta-World's full horizon (500 steps). Reported:
``info["success"]`` at any step and at the last step, and the mean first step of success.

Run: ``python3 benchmarks/metaworld_scripted.py [--tasks reach-v3 push-v3 ...] [--episodes 10] [--seed 0]``
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from tasks.metaworld import MetaWorldEnv  # noqa: E402

TASKS = ("reach-v3", "push-v3", "pick-place-v3", "door-open-v3", "button-press-v3")


def run(name: str, episodes: int, seed: int) -> dict:
    """Scripted-policy episodes of ``name``: success flags and first success steps."""
    from metaworld.policies import ENV_POLICY_MAP

    env = MetaWorldEnv(name, batch_size=[episodes], seed=seed)
    env.reset()
    policy = ENV_POLICY_MAP[name]()
    any_ok, last_ok, first = [], [], []
    for i, e in enumerate(env.envs):
        obs, hits = env._obs[i].copy(), []
        for _ in range(e.max_path_length):
            obs, _, _, _, info = e.step(policy.get_action(obs))
            hits.append(bool(info["success"]))
        any_ok.append(any(hits))
        last_ok.append(hits[-1])
        if any(hits):
            first.append(hits.index(True) + 1)
    env.close()
    return {"variants": env._variant.tolist(), "any": float(np.mean(any_ok)), "last": float(np.mean(last_ok)),
            "first_step": float(np.mean(first)) if first else float("nan")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(TASKS))
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    print(f"{'task':<18} {'success any step':>16} {'at last step':>12} {'first success':>13}  variants")
    for name in args.tasks:
        t0 = time.perf_counter()
        r = run(name, args.episodes, args.seed)
        print(f"{name:<18} {r['any']:>16.2f} {r['last']:>12.2f} {r['first_step']:>13.1f}  {r['variants']}"
              f"  ({time.perf_counter() - t0:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
