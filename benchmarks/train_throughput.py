"""One training iteration at ``budget=full``, part by part, against the floors it stands on.

For each case (TCE and BBRL × BMP and ProDMP on dense box pushing, 38 envs × 4 episodes, the
reference epochs) a worker process builds the run from the checkout's own ``conf/`` and times,
per iteration, the four parts of :func:`erl.train.train`'s loop:

- ``collect``: contexts → policy → MP → physics (TorchRL's ``Collector`` over ``EpisodicEnv``);
- ``advantages``: normaliser updates and ``loss.prepare`` (critic values, old log-likelihoods);
- ``policy``: the policy epochs (trust-region projection, likelihoods, backward, Adam);
- ``critic``: the critic epochs;

and, in the same process, the floors: (i) ``physics``: the batch's applied torques replayed
open loop by a bare ``mj_step`` loop over the same threads (the same contacts); (ii)
``critic-floor``: the same number of bare MLP + Adam steps of the critic's shape on the same
rows; (iii) ``policy-floor``: the same for the policy network alone (its mean MLP and free
covariance, loss = sum of outputs). ``train`` is the iteration time that :func:`erl.train.train`
itself logs (``perf/iteration_s``) for the same configuration, and ``train-physics`` the bare
replay of that run's own batches (the torques of each iteration, recorded from the task): the
``train`` line's floor is its own iteration's physics plus the two network floors, so that the
ratio compares the same work (a batch's physics varies by several per cent with its contacts).

Every number is the fastest over ``--iterations`` iterations (after one warm-up) and over
``--rounds`` interleaved rounds: all cases, and both checkouts with ``--baseline``, once per
round, so that a drift of this machine's speed hits both sides of a ratio.

Run: ``python benchmarks/train_throughput.py [--cases tce:bmp,tce:prodmp,bbrl:bmp,bbrl:prodmp]
[--iterations 2] [--rounds 2] [--threads 2] [--baseline DIR]``. ``--baseline DIR`` times another
checkout of erl (``git worktree add /tmp/base <commit>``) side by side.
"""

from __future__ import annotations

import argparse
import inspect
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import mujoco
import numpy as np
import torch
from torch import nn

# erl (and tasks) are imported inside the worker, from the checkout on its PYTHONPATH
ROOT = Path(__file__).resolve().parents[1]
PARTS = ("collect", "advantages", "policy", "critic")
FLOORS = ("physics", "critic-floor", "policy-floor")


# --------------------------------------------------------------------------- worker (one checkout)
def _overrides(algo: str, mp: str, threads: int) -> list[str]:
    return [f"algo={algo}", f"mp={mp}", "task=box_pushing_dense", "budget=full", "logger=none", "progress=false",
            "eval_every=0", f"num_threads={threads}"]


def _bare_physics(env, starts, torques, threads: int) -> float:
    """Seconds for a bare ``mj_step`` replay of ``torques`` [N, T, 7] from ``starts`` over ``threads`` threads."""
    from concurrent.futures import ThreadPoolExecutor

    from tasks.box_pushing.model import NUM_SUBSTEPS

    spec = mujoco.mjtState.mjSTATE_PHYSICS

    def replay(idx):
        d = mujoco.MjData(env.model)
        for i in idx:
            mujoco.mj_setState(env.model, d, starts[i], spec)
            for ctrl in torques[i]:
                d.ctrl[:] = ctrl
                mujoco.mj_step(env.model, d, nstep=NUM_SUBSTEPS)

    chunks = [c for c in np.array_split(np.arange(len(starts)), threads) if c.size]
    t0 = time.perf_counter()
    with ThreadPoolExecutor(len(chunks)) as pool:
        list(pool.map(replay, chunks))
    return time.perf_counter() - t0


def _bare_steps(net, params, x, steps: int, lr: float, weight_decay: float) -> float:
    """Seconds for ``steps`` bare forward + backward + Adam steps of ``net`` on ``x`` (loss = mean output)."""
    opt = torch.optim.Adam(params, lr=lr, weight_decay=weight_decay)
    t0 = time.perf_counter()
    for _ in range(steps):
        opt.zero_grad(set_to_none=True)
        net(x).mean().backward()
        opt.step()
    return time.perf_counter() - t0


def _erl(role: str, name: str):
    """``erl.<role>.<name>``, or ``erl.<name>`` in a checkout from before the layout by role (a --baseline);
    decided by the files of the checkout ``erl`` was imported from (an editable install of another
    checkout could otherwise answer the new path)."""
    import importlib

    import erl

    moved = (Path(erl.__file__).resolve().parent / role / f"{name}.py").exists()
    return importlib.import_module(f"erl.{role}.{name}" if moved else f"erl.{name}")


def worker(algo: str, mp_name: str, iterations: int, threads: int) -> dict[str, float]:
    """Times of the parts and floors in this process (erl imported from ``sys.path``)."""
    from hydra import compose, initialize_config_dir

    import erl
    import erl.train as erl_train  # also registers the config schemas

    has_execution = any((Path(erl.__file__).resolve().parent / sub / "execution.py").exists() for sub in ("", "collect"))
    # gone since the collector (and the module with it)
    EpisodeRunner = getattr(_erl("collect", "execution"), "EpisodeRunner", None) if has_execution else None
    make_optimizer, minibatches = _erl("run", "optim").make_optimizer, _erl("run", "optim").minibatches

    root = Path(erl.__file__).resolve().parents[1]
    torch.set_num_threads(threads)
    with initialize_config_dir(version_base="1.3", config_dir=str(root / "conf")):
        cfg = compose("config", overrides=_overrides(algo, mp_name, threads))
    torch.manual_seed(cfg.seed)
    setup = None if hasattr(erl_train, "build") else _erl("run", "setup")
    # the checked optimiser step: erl.run.optim's, or erl.train's own in an older checkout (a --baseline)
    gradient_step = getattr(erl_train, "_gradient_step", None) or _erl("run", "optim").gradient_step
    parts = (setup or erl_train).build(cfg)
    if not isinstance(parts, dict):  # erl.run.setup.RunParts; a --baseline checkout's build returns a dict
        parts = {"env": parts.task, "mp": parts.mp, "loss_fn": parts.loss, "policy": parts.policy,
                 "critic": parts.critic, "trust_region": parts.trust_region, "num_episodes": parts.num_episodes}
    env, mp, loss_fn, policy, critic, tr = (parts[k] for k in ("env", "mp", "loss_fn", "policy", "critic",
                                                               "trust_region"))
    a = cfg.algo
    policy_net, critic_net = policy.module, critic.module
    shared_cov = not policy_net.contextual_cov
    times = env.control_times
    if EpisodeRunner is not None:  # a checkout from before the collector (a --baseline)
        runner = EpisodeRunner(env, mp, policy)
    else:
        from torchrl.collectors import Collector

        EpisodicEnv, episodes = _erl("collect", "episodic_env").EpisodicEnv, _erl("collect", "episodic_env").episodes
        WeightSampler = _erl("nets", "policy").WeightSampler

        sampler = WeightSampler(policy)  # as erl.train: the k-th reset draws iteration k's contexts
        batches = iter(Collector(EpisodicEnv(env, mp, reset_seed=lambda k: k), sampler,
                                 frames_per_batch=parts["num_episodes"], total_frames=-1,
                                 auto_register_policy_transforms=False))
    popt = make_optimizer(policy, a.policy_lr, a.weight_decay)
    copt = make_optimizer(critic, a.critic_lr, a.weight_decay)
    n = parts["num_episodes"]
    best = {k: float("inf") for k in PARTS + FLOORS}
    spec = mujoco.mjtState.mjSTATE_PHYSICS
    for it in range(iterations + 1):  # the first iteration warms up
        gen = torch.Generator().manual_seed(it)
        env.set_seed(it)
        t = {}
        t0 = time.perf_counter()
        if EpisodeRunner is not None:
            start = runner.reset()
            starts = np.stack([_state(env.model, d, spec) for d in env._datas])
            policy_net.norm.update(start["context"])
            batch = runner.collect(start)
            t["collect"] = time.perf_counter() - t0
        else:  # erl.train's path: TorchRL's Collector over the episodic env
            if hasattr(sampler, "update_norm_next"):  # a checkout from before erl.collect.collection
                sampler.update_norm_next()
            batch = episodes(next(batches))
            t["collect"] = time.perf_counter() - t0
            env.set_seed(it)  # the same start states again, for the bare replay below
            env.reset()
            starts = np.stack([_state(env.model, d, spec) for d in env._datas])
            env.set_seed(it + 1)  # and back to the state of the collector's reset for the next batch
            env.reset()
        t0 = time.perf_counter()
        critic_net.norm.update(loss_fn.critic_inputs(batch))
        # checkouts before the LossModule losses (a --baseline) take the old call signatures
        legacy = hasattr(loss_fn, "policy_loss")
        batch = loss_fn.prepare(batch, critic, mp, times, gen) if legacy else loss_fn.prepare(batch, gen)
        t["advantages"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        for _ in range(a.policy_epochs):
            for idx in minibatches(n, a.policy_minibatches, gen):
                if legacy:
                    loss, _ = loss_fn.policy_loss(batch[idx], policy, tr, it, mp, times, shared_cov)
                else:
                    takes_iteration = "iteration" in inspect.signature(loss_fn.forward).parameters
                    if not takes_iteration:  # a --baseline checkout's loss reads it as an attribute
                        loss_fn.iteration = it
                    out = loss_fn(batch[idx], iteration=it) if takes_iteration else loss_fn(batch[idx])
                    loss = sum(v for k, v in out.items() if k.startswith("loss_"))
                gradient_step("policy", loss, popt, policy, policy_net, a.max_grad_norm)
        t["policy"] = time.perf_counter() - t0
        rows = loss_fn.critic_batch(batch)
        t0 = time.perf_counter()
        for _ in range(a.critic_epochs):
            for idx in minibatches(rows.shape[0], min(a.critic_minibatches, rows.shape[0]), gen):
                loss = loss_fn.critic_loss(rows[idx], critic)[0] if legacy else loss_fn.loss_critic(rows[idx])["loss_critic"]
                gradient_step("critic", loss, copt, critic, critic_net, a.max_grad_norm)
        t["critic"] = time.perf_counter() - t0

        # floors on the same batch
        t["physics"] = _bare_physics(env, starts, batch["action"].double().numpy(), env.num_threads)
        x = (rows["observation"] if "observation" in rows.keys() else rows["context"]).detach().clone()
        cnet = _mlp(x.shape[-1], 1, list(a.critic.hidden))
        steps = a.critic_epochs * min(a.critic_minibatches, rows.shape[0])
        t["critic-floor"] = _bare_steps(cnet, cnet.parameters(), x, steps, a.critic_lr, a.weight_decay)
        pnet = _PolicyFloor(batch["context"].shape[-1], mp.num_params, list(a.policy.hidden))
        steps = a.policy_epochs * a.policy_minibatches
        t["policy-floor"] = _bare_steps(pnet, pnet.parameters(), batch["context"], steps, a.policy_lr, a.weight_decay)
        if it > 0 or iterations == 0:
            best = {k: min(best[k], t[k]) for k in best}
    if hasattr(env, "close"):
        env.close()

    # what train() itself logs, same configuration, with the torques of its batches recorded
    recorded = _record_episodes(type(env))
    with tempfile.TemporaryDirectory() as run_dir:
        with initialize_config_dir(version_base="1.3", config_dir=str(root / "conf")):
            cfg = compose("config", overrides=_overrides(algo, mp_name, threads)
                          + [f"iterations={iterations + 1}", "logger=csv"])
        try:
            erl_train.train(cfg, run_dir)
        finally:
            recorded.stop()
        read_metrics = _erl("run", "metrics").read_metrics

        rows = read_metrics(Path(run_dir) / "metrics.csv")
    nets = best["critic-floor"] + best["policy-floor"]
    timed = list(range(1, len(rows))) or [0]  # the first iteration warms up
    if len(recorded.batches) == len(rows):  # one recorded batch per iteration (no evaluation episodes)
        physics = [_bare_physics(task, starts, torques, task.num_threads) for task, starts, torques in recorded.batches]
        it = min(timed, key=lambda i: rows[i]["perf/iteration_s"] / (physics[i] + nets))
        best["train"], best["train-physics"] = rows[it]["perf/iteration_s"], physics[it]
    else:  # a checkout whose task runs its episodes otherwise: the floors of the worker's batches
        best["train"] = min(rows[i]["perf/iteration_s"] for i in timed)
        best["train-physics"] = best["physics"]
    return best


class _record_episodes:
    """While alive, every ``run_episodes`` of ``task_cls`` records ``(task, start states, applied
    torques)``: the physics of train()'s own batches, for their bare replay."""

    def __init__(self, task_cls):
        self.task_cls, self.batches = task_cls, []
        self.original = task_cls.__dict__.get("run_episodes")
        if self.original is None:
            return
        spec, original, batches = mujoco.mjtState.mjSTATE_PHYSICS, self.original, self.batches

        def run_episodes(task, *args, **kwargs):
            starts = np.stack([_state(task.model, d, spec) for d in task._datas])
            out = original(task, *args, **kwargs)
            batches.append((task, starts, out["action"].double().numpy()))
            return out

        task_cls.run_episodes = run_episodes

    def stop(self) -> None:
        if self.original is not None:
            self.task_cls.run_episodes = self.original


def _state(model, data, spec) -> np.ndarray:
    out = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, out, spec)
    return out


def _mlp(i: int, o: int, hidden: list[int]) -> nn.Sequential:
    layers, d = [], i
    for h in hidden:
        layers += [nn.Linear(d, h), nn.LeakyReLU()]
        d = h
    return nn.Sequential(*layers, nn.Linear(d, o))


class _PolicyFloor(nn.Module):
    """The policy network alone: mean MLP plus a free lower-triangular factor, no MP, no projection."""

    def __init__(self, context_dim: int, num_params: int, hidden: list[int]):
        super().__init__()
        self.mean = _mlp(context_dim, num_params, hidden)
        self.tril = nn.Parameter(torch.zeros(num_params * (num_params + 1) // 2))
        self.num_params = num_params
        self.rows, self.cols = torch.tril_indices(num_params, num_params)

    def forward(self, c: torch.Tensor) -> torch.Tensor:
        tril = self.tril.new_zeros(self.num_params, self.num_params)
        tril[self.rows, self.cols] = self.tril
        return self.mean(c) + tril.sum()


# --------------------------------------------------------------------------- driver
def _merge_rounds(a: dict[str, float], b: dict[str, float]) -> dict[str, float]:
    """The fastest of two rounds per part and floor; ``train`` with its own batch's physics, from the
    round where their ratio is best (a pair, not two independent minima)."""
    out = {k: min(a[k], b[k]) for k in a}
    ratio = lambda t: t["train"] / (t["train-physics"] + t["critic-floor"] + t["policy-floor"])
    pick = a if ratio(a) <= ratio(b) else b
    out["train"], out["train-physics"] = pick["train"], pick["train-physics"]
    return out


def _run_worker(checkout: Path, algo: str, mp: str, iterations: int, threads: int) -> dict[str, float]:
    env = {**os.environ, "PYTHONPATH": str(checkout), "OMP_NUM_THREADS": str(threads)}
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", f"{algo}:{mp}", "--iterations", str(iterations),
           "--threads", str(threads)]
    proc = subprocess.run(cmd, cwd=str(checkout), env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"worker {algo}:{mp} in {checkout} failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", default="tce:bmp,tce:prodmp,bbrl:bmp,bbrl:prodmp")
    p.add_argument("--iterations", type=int, default=2, help="timed iterations per worker (after one warm-up)")
    p.add_argument("--rounds", type=int, default=2, help="interleaved rounds; the fastest counts")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--baseline", type=Path, default=None, help="another erl checkout, timed side by side")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        algo, mp = args.worker.split(":")
        print(json.dumps(worker(algo, mp, args.iterations, args.threads)))
        return
    cases = [tuple(c.split(":")) for c in args.cases.split(",")]
    sides = {"this": ROOT} | ({"baseline": args.baseline.resolve()} if args.baseline else {})
    best: dict[tuple, dict[str, float]] = {}
    for r in range(args.rounds):
        for case in cases:
            for side, checkout in sides.items():
                t = _run_worker(checkout, *case, args.iterations, args.threads)
                key = (side, case)
                best[key] = t if key not in best else _merge_rounds(best[key], t)
                print(f"round {r + 1}/{args.rounds} {side:8s} {case[0]}+{case[1]}: train {t['train']:.2f} s/iteration",
                      file=sys.stderr, flush=True)
    print(f"\nbudget=full, {args.threads} threads, fastest of {args.iterations} iterations x {args.rounds} rounds; "
          f"load average {os.getloadavg()[0]:.2f}")
    print("part over its floor: collect/physics, critic/critic-floor, policy/policy-floor; "
          "train (erl.train's logged iteration) over its own batch's physics plus the two network floors")
    head = f"{'case':14s} {'part':11s} {'this s':>8s} {'floor s':>8s} {'/floor':>7s}"
    if args.baseline:
        head += f" {'baseline s':>10s} {'speed-up':>8s}"
    print(head)
    floor_of = {"collect": "physics", "policy": "policy-floor", "critic": "critic-floor"}
    for case in cases:
        t = best[("this", case)]
        b = best.get(("baseline", case))
        floor_sum = t["train-physics"] + t["critic-floor"] + t["policy-floor"]
        for part in PARTS + ("train",):
            fl = floor_sum if part == "train" else t.get(floor_of.get(part, ""), float("nan"))
            line = f"{case[0] + '+' + case[1]:14s} {part:11s} {t[part]:8.3f} {fl:8.3f} {t[part] / fl:7.2f}"
            if b is not None:
                line += f" {b[part]:10.3f} {b[part] / t[part]:8.2f}"
            print(line)
        print(f"{'':14s} {'floors':11s} physics {t['physics']:.3f} (train's batch: {t['train-physics']:.3f}), "
              f"critic {t['critic-floor']:.3f}, policy {t['policy-floor']:.3f}")


if __name__ == "__main__":
    main()
