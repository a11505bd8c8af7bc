"""One TOP-ERL iteration, part by part, against the floors it stands on.

Builds the run from the checkout's ``conf/`` (``algo=top_erl`` with the given overrides; default:
ProDMP on dense random-start box pushing at the reference's sizes) and times, per iteration, the
parts of :func:`erl.run.top_erl_loop.train_top_erl`'s loop:

- ``collect``: contexts → policy → MP → physics (TorchRL's ``Collector`` over ``EpisodicEnv``);
- ``critic``: the critic steps (replay sample, N-step targets with the target critic and a
  re-planned policy sample, transformer forward and backward, AdamW, Polyak step);
- ``policy``: the policy steps (projection, reparameterised segments, critic forward, backward, Adam);

and their floors, on the same sizes: ``physics``: the task's ``run_episodes`` of the batch's
desired trajectories alone after a reset (no policy, no MP); ``critic-floor``: bare forward + backward + AdamW
steps of the same transformer on the same number of segment tokens (executed actions, loss = mean
of the outputs: no targets, no re-planning); ``policy-floor``: bare policy-network steps on the
same contexts (loss = sum of its outputs) plus the critic's forward and backward on as many
segment tokens (the policy's gradient passes through the critic; no MP, re-planning or projection). Each part's time is the fastest over ``--iterations``
after one warm-up; the ratio part / floor says how much each part costs above its floor.

Run: ``python benchmarks/top_erl_iteration.py [--iterations 3] [--threads 2] [override ...]``, e.g.
``python benchmarks/top_erl_iteration.py task=via_point mp=bmp``.
"""

from __future__ import annotations

import argparse
import time

import torch


def _fastest(fn, repeats: int) -> float:
    fn()  # warm-up
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("overrides", nargs="*",
                        default=["mp=prodmp_reference", "task=box_pushing_random_init_dense"])
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    from hydra import compose, initialize_config_dir

    import erl.run.config  # noqa: F401  (registers the schemas conf/ extends)
    from erl.algos.loss import loss_total
    from erl.algos.top_erl import REPLAY_KEYS, random_segments
    from erl.run.top_erl_loop import build_top_erl, make_replay_buffer
    from erl.collect.collection import IterationSeeds, make_collector
    from erl.collect.episodic_env import EpisodicEnv, episodes
    from erl.nets.policy import WeightSampler
    from erl.run.paths import conf_dir

    with initialize_config_dir(version_base="1.3", config_dir=str(conf_dir())):
        cfg = compose("config", overrides=["algo=top_erl", "eval_every=0", *args.overrides])
    parts = build_top_erl(cfg)
    env, mp, loss_fn, policy, critic = parts["env"], parts["mp"], parts["loss_fn"], parts["policy"], parts["critic"]
    algo = cfg.algo
    sampler = WeightSampler(policy)
    local = EpisodicEnv(env, mp, reset_seed=IterationSeeds(cfg.seed, 0))  # this process, as collector=local
    collector = make_collector("local", sampler, env=local, policy_device="cpu", steps_per_episode=1)
    batches = iter(collector)
    replay = make_replay_buffer(algo.buffer_size, algo.batch_size)
    policy_opt = torch.optim.Adam(policy.parameters(), lr=algo.policy_lr)
    critic_opt = torch.optim.AdamW(critic.parameters(), lr=algo.critic_lr)
    holder = {}

    def collect():
        with torch.no_grad():
            holder["batch"] = episodes(next(batches))
        replay.extend(holder["batch"].select(*REPLAY_KEYS))

    def critic_steps():
        for _ in range(algo.critic_epochs):
            loss = loss_fn.loss_critic(replay.sample())["loss_critic"]
            critic_opt.zero_grad(set_to_none=True)
            loss.backward()
            critic_opt.step()
            loss_fn.update_target_critic()

    def policy_steps():
        for _ in range(algo.policy_epochs):
            loss = loss_total(loss_fn(replay.sample()))
            policy_opt.zero_grad(set_to_none=True)
            loss.backward()
            policy_opt.step()

    t_collect = _fastest(collect, args.iterations)
    while len(replay) < algo.batch_size:
        collect()
    batch = holder["batch"]

    def physics():  # a reset, as every collected batch starts with one, and the episodes
        with torch.no_grad():
            env.reset()
            env.run_episodes(batch["pos_des"], batch["vel_des"])

    def critic_floor():
        for _ in range(algo.critic_epochs):
            sample = replay.sample()
            segments = random_segments(env.num_steps, algo.loss.max_segments, pad=True)
            steps = segments[:, :-1].clamp(max=env.num_steps - 1)
            actions = torch.cat([sample["pos_des"], sample["vel_des"]], -1)[:, steps]
            state = sample["observation"][:, segments[:, 0]]
            out = critic(state, actions, segments[:, 0].expand(state.shape[0], -1))
            critic_opt.zero_grad(set_to_none=True)
            out.mean().backward()
            critic_opt.step()

    def policy_floor():
        from tensordict import TensorDict

        for _ in range(algo.policy_epochs):
            sample = replay.sample()
            ctx = sample["context"]
            td = policy(TensorDict({"context": ctx}, batch_size=ctx.shape[:1]))
            # the critic's forward and backward on as many segment tokens, as the policy's gradient
            # passes through it (here into the executed actions: no MP, no re-planning, no projection)
            segments = random_segments(env.num_steps, algo.loss.max_segments, pad=True)
            steps = segments[:, :-1].clamp(max=env.num_steps - 1)
            actions = torch.cat([sample["pos_des"], sample["vel_des"]], -1)[:, steps].requires_grad_(True)
            state = sample["observation"][:, segments[:, 0]]
            critic.requires_grad_(False)  # as TopErlLoss: the gradient flows through the critic, not into it
            out = critic(state, actions, segments[:, 0].expand(state.shape[0], -1))
            policy_opt.zero_grad(set_to_none=True)
            (td["weight_mean"].sum() + td["weight_scale_tril"].sum() + out.mean()).backward()
            critic.requires_grad_(True)
            policy_opt.step()

    rows = [("collect", t_collect, "physics", _fastest(physics, args.iterations)),
            ("critic", _fastest(critic_steps, args.iterations), "critic-floor", _fastest(critic_floor, args.iterations)),
            ("policy", _fastest(policy_steps, args.iterations), "policy-floor", _fastest(policy_floor, args.iterations))]
    print(f"TOP-ERL iteration ({' '.join(args.overrides)}; {parts['num_episodes']} episodes, "
          f"{algo.critic_epochs} critic / {algo.policy_epochs} policy steps of {algo.batch_size} episodes, "
          f"{args.threads} threads)")
    for part, t, floor, f in rows:
        print(f"  {part:8s} {t:8.3f} s   {floor:13s} {f:8.3f} s   ratio {t / f:6.2f}")
    collector.shutdown()


if __name__ == "__main__":
    main()
