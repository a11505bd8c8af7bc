"""MetaWorldEnv: TorchRL specs, contexts = the library's goal variants, tracking, Meta-World's own
scripted policies succeed through the adapter, bad names refused, a tiny training run."""

import pickle

import numpy as np
import pytest
import torch
from torchrl.envs import check_env_specs

metaworld = pytest.importorskip("metaworld", reason="scripts/install.sh installs metaworld 3.1.1")

from tasks.metaworld import MetaWorldEnv, mt1_names  # noqa: E402

torch.set_num_threads(1)


def _rand_vec(env: MetaWorldEnv, i: int) -> np.ndarray:
    """The goal variant of episode ``i`` as Meta-World stores it in its task (``rand_vec``)."""
    return pickle.loads(env.variants[env._variant[i]].data)["rand_vec"]


def test_check_env_specs_and_shapes():
    env = MetaWorldEnv("reach-v3", batch_size=[2], seed=0)
    check_env_specs(env)
    td = env.reset()
    assert env.num_dof == 4 and env.dt == pytest.approx(0.0125) and env.num_steps == 400
    assert env.duration == pytest.approx(5.0)
    assert torch.allclose(env.control_times, 0.0125 * torch.arange(1, 401))
    assert td["observation"].shape == (2, env.obs_dim) == (2, 39)
    assert td["init_pos"].shape == td["init_vel"].shape == (2, 4)
    assert torch.equal(td["init_vel"], torch.zeros(2, 4))
    # the start is the mocap, welded to the hand: within a few mm of the hand position obs[0:3]
    assert torch.allclose(td["init_pos"][:, :3], td["observation"][:, :3], atol=0.01)


@pytest.mark.parametrize("where", ["observation", "qacc", "reward"])
def test_a_non_finite_state_ends_only_its_episode(where):
    """A step whose observation, accelerations or reward is not finite ends that episode as unstable
    (held from the step before), the other episode runs on as without it."""
    pair = [MetaWorldEnv("reach-v3", batch_size=[2], duration=0.5, seed=0) for _ in range(2)]
    starts = [e.reset()["init_pos"] for e in pair]
    assert torch.equal(*starts)  # the same goal variants and start
    pos = starts[0][:, None].expand(2, pair[0].num_steps, 4).clone()
    clean = pair[0].run_episodes(pos, torch.zeros_like(pos))
    env = pair[1]
    sick, step, calls = env.envs[1], env.envs[1].step, []

    def step_going_bad(action):
        obs, reward, *rest = step(action)
        calls.append(1)
        if len(calls) == 12:  # the 12th step
            if where == "observation":
                obs = obs.copy()
                obs[5] = float("inf")
            elif where == "qacc":
                sick.data.qacc[2] = float("nan")
            else:
                reward = float("nan")
        return (obs, reward, *rest)

    sick.step = step_going_bad
    out = env.run_episodes(pos, torch.zeros_like(pos))
    assert out["unstable"].tolist() == [False, True]
    assert torch.equal(out["observation"][0], clean["observation"][0])
    for key in ("observation", "reward", "episode_return"):
        assert torch.isfinite(out[key]).all(), key
    assert torch.equal(out["observation"][1, 12:], out["observation"][1, 11:12].expand(env.num_steps - 11, 39))


@pytest.mark.parametrize("name", ["reach-v3", "push-v3"])
def test_context_is_the_object_and_goal_of_the_drawn_variant(name):
    env = MetaWorldEnv(name, batch_size=[3], seed=1)
    td = env.reset()
    assert env.context_dim == 6  # reach, push: object obs[4:7] and goal obs[36:39]
    obs = td["observation"].double()
    assert torch.equal(td["context"], torch.cat([obs[:, 4:7], obs[:, 36:39]], -1).float())
    for i in range(3):
        # reach-v3 / push-v3 draw rand_vec = [object xyz, goal xyz] (their reset_model; push puts
        # the goal at the object's height)
        rand_vec = _rand_vec(env, i)
        assert np.allclose(td["context"][i, 3:5].numpy(), rand_vec[3:5], atol=1e-6)
        assert np.allclose(td["context"][i, :2].numpy(), rand_vec[:2], atol=2e-3)  # object after settling
    assert torch.equal(env.batch_contexts, td["context"])


@pytest.mark.parametrize("name, slices", [("plate-slide-v3", ((36, 39),)), ("hammer-v3", ((4, 7),))])
def test_context_is_what_the_task_varies(name, slices):
    """fancy_gym's Meta-World MP wrappers list plate-slide among the tasks where only the goal
    changes and hammer among those where only the object does (their context masks)."""
    env = MetaWorldEnv(name, batch_size=[1])
    assert env._context_slices == slices and env.context_dim == 3


def test_variants_are_seeded():
    a, b = MetaWorldEnv("reach-v3", batch_size=[4], seed=3), MetaWorldEnv("reach-v3", batch_size=[4], seed=3)
    ca, cb = a.reset()["context"], b.reset()["context"]
    assert torch.equal(ca, cb)
    a.set_seed(4)
    assert not torch.equal(a.reset()["context"], ca)


def test_uniform_goals_are_fresh_draws_over_the_tasks_reset_space():
    """goals="uniform" (fancy_gym's sampling): reach's goals, read from the reset observations, lie in
    the env's own reset space (Meta-World's ``_random_reset_space``), are what the env drew
    (``_last_rand_vec``), all differ, none is one of MT1's 50 variants, and spread as uniform draws do."""
    env = MetaWorldEnv("reach-v3", batch_size=[64], seed=0, goals="uniform")
    goal = env.reset()["observation"][:, 36:39].double().numpy()
    space = env.envs[0]._random_reset_space  # reach: [object xyz, goal xyz]
    lo, hi = space.low[3:], space.high[3:]
    assert ((goal >= lo - 1e-6) & (goal <= hi + 1e-6)).all()
    for i, e in enumerate(env.envs):
        assert np.allclose(e._last_rand_vec[3:], goal[i], atol=1e-6)
    assert len(np.unique(goal.round(6), axis=0)) == 64
    variants = env._variant_obs[:, 36:39]
    assert np.linalg.norm(goal[:, None] - variants[None], axis=-1).min() > 1e-4
    # each coordinate's mean within 4 standard errors of the midpoint (uniform: sd = width / sqrt(12))
    assert (np.abs(goal.mean(0) - (lo + hi) / 2) < 4 * (hi - lo) / np.sqrt(12) / np.sqrt(64)).all()
    assert (goal.std(0) > 0.2 * (hi - lo)).all()


def test_uniform_goals_are_seeded_and_the_same_however_the_batch_is_sharded():
    from tensordict import TensorDict

    whole = MetaWorldEnv("push-v3", batch_size=[4], seed=5, goals="uniform")
    td = whole.reset()
    shard = MetaWorldEnv("push-v3", batch_size=[2], seed=5, shard=(2, 4), goals="uniform")
    part = shard.reset()
    assert torch.equal(part["context"], td["context"][2:]) and torch.equal(shard.batch_contexts, td["context"])
    assert torch.equal(whole.batch_contexts, td["context"])
    assert torch.equal(MetaWorldEnv("push-v3", batch_size=[4], seed=5, goals="uniform").reset()["context"],
                       td["context"])
    after = whole.reset()
    assert not torch.equal(after["context"], td["context"])  # every reset draws afresh
    mask = torch.tensor([[True], [False], [False], [True]])
    partial = whole._reset(TensorDict({"_reset": mask}, batch_size=[4]))["context"]  # the task's own rows, all
    assert torch.equal(partial[1:3], after["context"][1:3])
    assert (partial[[0, 3], 3:] != after["context"][[0, 3], 3:]).any(-1).all()
    with pytest.raises(ValueError, match=r"goals must be one of \['variants', 'uniform'\], got 'mt50'"):
        MetaWorldEnv("push-v3", goals="mt50")


def test_shards_reset_the_rows_of_the_whole_batch():
    whole = MetaWorldEnv("reach-v3", batch_size=[4], seed=5).reset()["context"]
    shard = MetaWorldEnv("reach-v3", batch_size=[2], seed=5, shard=(2, 4))
    assert torch.equal(shard.reset()["context"], whole[2:])
    assert torch.equal(shard.batch_contexts, whole)


def test_observation_context_is_the_whole_reset_observation():
    """``context="observation"`` (TCE_RL's policy input): the 39 entries of each episode's reset
    observation, in every shard, and the whole batch's as its variants' reset observations."""
    whole = MetaWorldEnv("push-v3", batch_size=[4], seed=5, context="observation")
    shard = MetaWorldEnv("push-v3", batch_size=[2], seed=5, shard=(2, 4), context="observation")
    td, part = whole.reset(), shard.reset()
    assert whole.context_dim == 39 and td["context"].shape == (4, 39)
    assert torch.equal(td["context"], td["observation"]) and torch.equal(part["context"], td["context"][2:])
    assert torch.equal(whole.batch_contexts, td["context"]) and torch.equal(shard.batch_contexts, td["context"])
    masked = MetaWorldEnv("push-v3", batch_size=[4], seed=5).reset()["context"]  # the same draw of variants
    assert torch.equal(masked, torch.cat([td["context"][:, 4:7], td["context"][:, 36:39]], -1))
    with pytest.raises(ValueError, match=r"context must be one of \['mask', 'observation'\], got 'goal'"):
        MetaWorldEnv("push-v3", context="goal")


def test_bad_names_and_durations_are_refused():
    names = mt1_names()
    assert len(names) == 50 and "reach-v3" in names and "door-open-v3" in names
    with pytest.raises(ValueError, match=r"reach-v2.*door-open-v3.*reach-v3.*window-close-v3"):
        MetaWorldEnv("reach-v2")
    with pytest.raises(ValueError, match=r"500"):
        MetaWorldEnv("reach-v3", duration=7.0)  # 560 steps: beyond Meta-World's horizon
    with pytest.raises(ValueError, match=r"multiple of dt"):
        MetaWorldEnv("reach-v3", duration=1.001)


def test_library_class_fails_on_this_mujoco_and_the_adapter_constructs():
    """metaworld 3.1.1 writes 11 weld values into eq_data rows of mjNEQDATA (12 on MuJoCo 4)."""
    import mujoco

    if mujoco.mjNEQDATA == 11:
        pytest.skip("MuJoCo with 11 eq_data entries: the library constructs as it is")
    with pytest.raises(ValueError, match="broadcast"):
        metaworld.env_dict.ALL_V3_ENVIRONMENTS["reach-v3"]()
    env = MetaWorldEnv("reach-v3", batch_size=[1])
    weld = env.envs[0].model.eq_data[env.envs[0].model.eq_type == mujoco.mjtEq.mjEQ_WELD]
    assert weld.shape[0] >= 1
    assert np.array_equal(weld[:, :11], np.tile([0, 0, 0, 0, 0, 0, -1, 0, 0, 0, 5.0], (weld.shape[0], 1)))


def test_tracking_puts_the_mocap_on_the_desired_path():
    """Steps below 1 cm: the mocap lands on each desired position (Meta-World moves it by action / 100)."""
    env = MetaWorldEnv("reach-v3", batch_size=[2], duration=1.0, seed=0)
    start = env.reset()["init_pos"]
    s = torch.linspace(0, 1, env.num_steps).view(1, -1, 1)
    pos = start[:, None] + s * torch.tensor([0.08, -0.05, 0.06, 0.0])  # ~1.4 mm per step
    out = env.run_episodes(pos, torch.zeros_like(pos))
    assert torch.allclose(out["pos"][:, 1:, :3], pos[..., :3], atol=1e-6)
    assert (out["observation"][:, -1, :3] - pos[:, -1, :3]).norm(dim=-1).max() < 0.01  # the hand follows
    assert out["reward"].shape == (2, env.num_steps) and torch.isfinite(out["reward"]).all()
    assert out["episode_return"].shape == (2,) and not out["unstable"].any()
    # a jump of 10 cm is clipped to 1 cm per step
    far = start[:, None].expand(2, env.num_steps, 4) + torch.tensor([0.1, 0.0, 0.0, 0.0])
    env.reset()
    out = env.run_episodes(far, torch.zeros_like(far))
    assert torch.allclose(out["pos"][:, 1, 0] - start[:, 0], torch.full((2,), 0.01), atol=1e-6)
    assert torch.allclose(out["action"][:, 0, 0], torch.ones(2))


def test_non_finite_requests_end_only_their_episode():
    env = MetaWorldEnv("reach-v3", batch_size=[2], duration=0.5, seed=0)
    start = env.reset()["init_pos"]
    pos = start[:, None].expand(2, env.num_steps, 4).clone()
    pos[1, 10:, 0] = float("nan")
    out = env.run_episodes(pos, torch.zeros_like(pos))
    assert out["unstable"].tolist() == [False, True] and not out["success"][1]
    for key in ("observation", "reward", "pos", "pos_des", "vel_des", "action", "episode_return"):
        assert torch.isfinite(out[key]).all(), key
    assert torch.equal(out["observation"][1, 11:], out["observation"][1, 10:11].expand(env.num_steps - 10, 39))


@pytest.mark.parametrize("goals", ["variants", "uniform"])
@pytest.mark.parametrize("name", ["reach-v3", "push-v3"])
def test_scripted_policies_succeed_through_the_adapter(name, goals):
    """Meta-World's bundled scripted policy on the adapter's envs (weld fix included), 3 episodes."""
    from metaworld.policies import ENV_POLICY_MAP

    env = MetaWorldEnv(name, batch_size=[3], seed=2, goals=goals)
    env.reset()
    policy = ENV_POLICY_MAP[name]()
    for i, e in enumerate(env.envs):
        obs, succeeded = env._obs[i].copy(), False
        for _ in range(e.max_path_length):
            obs, _, _, _, info = e.step(policy.get_action(obs))
            if info["success"]:
                succeeded = True
                break
        assert succeeded, f"{name} variant {env._variant[i]}"


@pytest.mark.parametrize("goals", ["variants", "uniform"])
def test_a_plan_to_the_goal_succeeds_and_holding_still_does_not(goals):
    """Through run_episodes (the path an MP's plan takes): a straight desired path from the start to
    the goal the observation gives (obs[36:39]), held from 2/3 of the episode, ends at the goal in
    most reach episodes; the start held throughout succeeds in none (reach's goals lie away from it)."""
    env = MetaWorldEnv("reach-v3", batch_size=[8], seed=0, goals=goals)
    td = env.reset()
    start, goal = td["init_pos"], td["observation"][:, 36:39]
    s = (torch.linspace(0, 1, env.num_steps) * 1.5).clamp(max=1).view(1, -1, 1)
    plan = start[:, None].repeat(1, env.num_steps, 1)
    plan[..., :3] = start[:, None, :3] + s * (goal - start[:, :3])[:, None]
    out = env.run_episodes(plan, torch.zeros_like(plan))
    assert out["success"].float().mean() >= 0.75
    assert ((out["observation"][:, -1, :3] - goal).norm(dim=-1) < 0.05).float().mean() >= 0.9
    env.set_seed(0)
    td = env.reset()
    assert torch.equal(td["observation"][:, 36:39], goal)  # the same goals: the draw is seeded
    held = env.run_episodes(td["init_pos"][:, None].repeat(1, env.num_steps, 1), torch.zeros_like(plan))
    assert not held["success"].any() and not held["success_any"].any()
    assert (held["episode_return"] < out["episode_return"]).all()


def test_one_training_iteration(tmp_path):
    """erl.train with task=metaworld end to end, tiny sizes (1 s episodes), episodes logged to MCAP
    with the hand's path of render_spec."""
    from hydra import compose, initialize_config_dir

    from erl.run.metrics import read_metrics
    from erl.run.paths import conf_dir
    from erl.train import train

    overrides = ["task=metaworld", "task.env_name=reach-v3", "task.duration=1.0", "algo.loss.num_points=10", "iterations=1", "progress=false",
                 "num_threads=1", "algo.num_envs=2", "algo.episodes_per_env=1", "num_eval=2",
                 "algo.policy_epochs=1", "algo.critic_epochs=1", "algo.critic.hidden=[16]", "logger=[csv,mcap]",
                 "logger.mcap.log_every=1", "logger.mcap.num_episodes=1"]
    with initialize_config_dir(version_base="1.3", config_dir=str(conf_dir())):
        cfg = compose("config", overrides=overrides)
    train(cfg, tmp_path)
    rows = read_metrics(tmp_path / "metrics.csv")
    assert len(rows) == 1
    assert 0.0 <= float(rows[0]["train/success_rate"]) <= 1.0 and np.isfinite(float(rows[0]["train/return"]))
    from erl.logging.reader import read_mcap

    (episode,) = read_mcap(tmp_path).episodes
    hand = episode.data["hand_pos"]
    assert hand.shape == (81, 3) and torch.allclose(hand, episode.data["observation"][:, :3].to(hand))


@pytest.mark.parametrize("success_at", ["last", "any"])
def test_success_counts_the_last_step_or_any_step(success_at):
    """A reach that touches the goal halfway and returns: Meta-World's info["success"] holds at
    some step but not at the last one."""
    env = MetaWorldEnv("reach-v3", batch_size=[2], duration=2.5, success_at=success_at, seed=0)
    td = env.reset()
    start = td["init_pos"]
    tcp_offset = torch.tensor(np.stack([e.tcp_center - e.data.mocap_pos[0] for e in env.envs]), dtype=torch.float32)
    goal = start.clone()
    goal[:, :3] = td["context"][:, 3:6] - tcp_offset  # the mocap where the fingers' centre is on the goal
    half = env.num_steps // 2
    s = torch.linspace(0, 1, half).view(1, -1, 1)
    pos = torch.cat([start[:, None] + s * (goal - start)[:, None], goal[:, None] + s * (start - goal)[:, None]], 1)
    out = env.run_episodes(pos, torch.zeros_like(pos))
    assert out["success_any"].bool().all()
    assert out["success"].tolist() == ([False, False] if success_at == "last" else [True, True])
    assert torch.equal(env.success(), out["success"])
    with pytest.raises(ValueError, match="success_at"):
        MetaWorldEnv("reach-v3", success_at="end")


def test_run_episodes_equals_the_step_loop():
    """The whole-episode path and TorchRL's step (replanning's path) run the same physics."""
    env = MetaWorldEnv("push-v3", batch_size=[2], duration=0.5, seed=4)
    g = torch.Generator().manual_seed(0)
    env.set_seed(7)
    start = env.reset()["init_pos"]
    pos = start[:, None] + 0.05 * torch.randn(2, env.num_steps, 4, generator=g).cumsum(1) / env.num_steps ** 0.5
    vel = torch.zeros_like(pos)
    out = env.run_episodes(pos, vel)
    env.set_seed(7)
    td = env.reset()
    obs, rew = [td["observation"]], []
    for t in range(env.num_steps):
        td.set("action", torch.cat([pos[:, t], vel[:, t]], -1))
        td = env.step(td)["next"]
        obs.append(td["observation"])
        rew.append(td["reward"][:, 0])
    assert td["truncated"].all() and not td["terminated"].any()
    assert torch.equal(torch.stack(obs, 1), out["observation"])
    assert torch.equal(torch.stack(rew, 1), out["reward"])
    assert torch.equal(env.success(), out["success"])
    assert torch.equal(env.episode_summary()["success_any"], out["success_any"])
    assert torch.equal(env.joint_state()[0], out["pos"][:, -1])
