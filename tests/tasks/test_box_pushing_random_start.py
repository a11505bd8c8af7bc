"""Random-start box pushing (fancy_gym's BoxPushingRandomInit*): its start distribution and context,
shards that reset and run exactly what the whole batch does, and its conf/task options."""

from __future__ import annotations

import inspect
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from scipy import stats

import erl.run.config  # noqa: F401  (registers the schemas)
from erl.collect.collection import IterationSeeds
from erl.collect.episodic_env import SAMPLING_KEY, EpisodicEnv
from mp.bmp import BMP
from tasks.box_pushing import BoxPushingEnv
from tasks.box_pushing.ik import forward_kinematics, solve_ik

ROOT = Path(__file__).resolve().parents[2]
N = 7
SPLITS = [((0, 3), (3, 2), (5, 2)), ((0, 1), (1, 6))]


def _pushes(init_pos: torch.Tensor, num_steps: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The same smooth joint-space sweep from each episode's start (rad, rad/s), [N, T, 7] each:
    enough motion for the rod to reach the box in some episodes."""
    t = torch.linspace(0.0, 1.0, num_steps, dtype=torch.float64)
    shape = torch.tensor([0.6, 0.3, 0.0, 0.4, 0.0, -0.3, 0.0], dtype=torch.float64)
    s = 0.5 - 0.5 * torch.cos(torch.pi * t)  # 0 -> 1 with zero end velocities
    ds = 0.5 * torch.pi * torch.sin(torch.pi * t) / (num_steps * 0.02)
    pos = init_pos.double()[:, None] + s[None, :, None] * shape
    vel = (ds[:, None] * shape).expand(init_pos.shape[0], num_steps, 7)
    return pos, vel.contiguous()


@pytest.mark.parametrize("split", SPLITS, ids=["3+2+2", "1+6"])
def test_shards_reset_and_run_what_the_whole_batch_does(split):
    whole = BoxPushingEnv(batch_size=[N], random_start=True, seed=4, num_threads=1)
    shards = [BoxPushingEnv(batch_size=[n], random_start=True, seed=4, num_threads=1, shard=(off, N))
              for off, n in split]
    for reset in range(2):  # the second reset continues each generator as the whole task's does
        ref = whole.reset()
        outs = [s.reset() for s in shards]
        for key in ("context", "init_pos", "init_vel", "observation"):
            assert torch.equal(torch.cat([o[key] for o in outs]), ref[key]), (reset, key)
        for s in shards:
            assert torch.equal(s.batch_contexts, ref["context"]), reset
    pos, vel = _pushes(ref["init_pos"], whole.num_steps)
    ref_ep = whole.run_episodes(pos, vel)
    rows = [slice(off, off + n) for off, n in split]
    parts = [s.run_episodes(pos[r], vel[r]) for s, r in zip(shards, rows)]
    assert ref_ep["final_pos_error"].min() < ref_ep["final_pos_error"].max()  # the episodes differ
    for key in ref_ep.keys():
        assert torch.equal(torch.cat([p[key] for p in parts]), ref_ep[key]), key


def test_sharded_episodic_envs_step_as_the_whole_batch():
    """One iteration of erl's episodic env (what every collector steps): the same contexts, the same
    whole-batch context moments in the sampling entry, and the same episodes."""
    mp = BMP(7, 8, duration=2.0, end="vel", weights_scale=0.3)
    weights = torch.randn(4, mp.num_params, generator=torch.Generator().manual_seed(0))

    def step(task):
        env = EpisodicEnv(task, mp, reset_seed=IterationSeeds(2))
        td = env.reset()
        off = task.episode_offset
        td.set("action", weights[off:off + task.batch_size[0]])
        return td, env.step(td)

    whole = step(BoxPushingEnv(batch_size=[4], random_start=True, seed=0, num_threads=1))
    parts = [step(BoxPushingEnv(batch_size=[2], random_start=True, seed=0, num_threads=1, shard=(off, 4)))
             for off in (0, 2)]
    for key in ("context", "init_pos", (SAMPLING_KEY, "context_mean"), (SAMPLING_KEY, "context_var"),
                (SAMPLING_KEY, "episode_index")):
        assert torch.equal(torch.cat([p[0][key] for p in parts]), whole[0][key]), key
    for key in ("observation", "pos_des", "reward", "episode_return", "success"):
        key = ("next", "rollout", key)
        assert torch.equal(torch.cat([p[1][key] for p in parts]), whole[1][key]), key


def test_start_posture_is_the_start_state_and_per_episode():
    """As in fancy_gym, the context's joints are the joint positions the episode starts from (at
    rest), and each episode's posture is the IK of its own box position alone (rod tip 5 cm up,
    pointing down; the Franka DH kinematics as an independent check)."""
    env = BoxPushingEnv(batch_size=[5], random_start=True, seed=9, num_threads=1)
    td = env.reset()
    ctx = td["context"]
    assert torch.equal(ctx[:, 8:], td["init_pos"]) and not td["init_vel"].any()
    start_xy = ctx[:, 4:6].double().numpy()
    q = np.concatenate([solve_ik(np.array([[*xy, 0.05]]))[0] for xy in env._start[:, :2]])
    assert np.array_equal(q.astype(np.float32), ctx[:, 8:].numpy())  # one episode at a time: the same
    tip, rot = forward_kinematics(q)
    np.testing.assert_allclose(tip[:, :2], start_xy, atol=2e-4)
    np.testing.assert_allclose(tip[:, 2], 0.05, atol=2e-4)
    np.testing.assert_allclose(rot[:, :, 2], np.tile([0.0, 0.0, -1.0], (5, 1)), atol=2e-3)
    env.close()


def test_start_and_goal_distribution_is_the_reference_one():
    """fancy_gym's sample_context: box x ~ U[0.3, 0.6], y ~ U[-0.45, 0.45], yaw ~ U[0, 2 pi) (no
    start is rejected); the goal from the same region at least 0.3 m away (Kolmogorov-Smirnov)."""
    n = 300
    env = BoxPushingEnv(batch_size=[n], random_start=True, seed=1, num_threads=1, settle_steps=0)
    env.reset()
    start, goal = env._start, env._goal_pos
    for values, (lo, hi) in ((start[:, 0], (0.3, 0.6)), (start[:, 1], (-0.45, 0.45)), (start[:, 2], (0, 2 * np.pi))):
        assert stats.kstest(values, stats.uniform(lo, hi - lo).cdf).pvalue > 1e-3
    assert (np.linalg.norm(goal[:, :2] - start[:, :2], axis=1) >= 0.3).all()
    assert ((goal[:, 0] >= 0.3) & (goal[:, 0] <= 0.6) & (np.abs(goal[:, 1]) <= 0.45)).all()
    env.close()


# ---------------------------------------------------------------------- conf/task
def _compose(*overrides):
    with initialize_config_dir(version_base="1.3", config_dir=str(ROOT / "conf")):
        return compose("config", overrides=list(overrides))


REWARDS = ["dense", "temporal_sparse", "temporal_spatial_sparse"]


@pytest.mark.parametrize("reward", REWARDS)
def test_random_init_tasks_compose_and_specialise_as_the_fixed_start_ones(reward):
    task = f"box_pushing_random_init_{reward}"
    for algo in ("tce", "bbrl"):
        cfg = _compose(f"task={task}", f"algo={algo}", "budget=full")
        erl.run.config.validate(cfg)
        assert cfg.task._target_ == "tasks.box_pushing.BoxPushingEnv"
        assert cfg.task.random_start is True and cfg.task.reward == reward
        fixed = _compose(f"task=box_pushing_{reward}", f"algo={algo}", "budget=full")
        assert cfg.algo == fixed.algo, (algo, reward)
    # the specialised values of TCE_RL's box_push_random_init configs (horeka.yaml's list: dense with
    # lr_policy 3e-4 and 4 episodes per env, temporal sparse with 1e-4 and 2)
    tce = _compose(f"task={task}", "algo=tce", "budget=full").algo
    assert (tce.policy_lr, tce.episodes_per_env) == ((3e-4, 4) if reward == "dense" else (1e-4, 2))


@pytest.mark.parametrize("reward", REWARDS)
def test_random_init_yaml_sets_only_what_differs_from_the_code(reward):
    raw = OmegaConf.to_container(OmegaConf.load(ROOT / "conf" / "task" / f"box_pushing_random_init_{reward}.yaml"))
    raw.pop("defaults")
    defaults = {k: p.default for k, p in inspect.signature(BoxPushingEnv.__init__).parameters.items()}
    assert raw == {"random_start": True, **({} if reward == "dense" else {"reward": reward})}
    for key, value in raw.items():
        assert value != defaults[key], key


def test_random_init_task_instantiates_a_random_start_env():
    from hydra.utils import instantiate

    env = instantiate(_compose("task=box_pushing_random_init_dense").task, batch_size=[2], seed=0, num_threads=1)
    assert env.random_start and env.context_dim == 15 and env.reset()["context"].shape == (2, 15)
    env.close()
