"""HopperJumpEnv: TorchRL specs, the reference's constants, reward and max_height by hand from the
recorded states, shards = the whole batch, unstable episodes, and the Hydra task config."""

from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import check_env_specs

from tasks.hopper_jump import HopperJumpEnv

torch.set_num_threads(1)

T = 250  # fancy_gym hopper_jump.py: MAX_EPISODE_STEPS_HOPPERJUMP


def _rot_y(phi: np.ndarray, x: float, z: float) -> tuple[np.ndarray, np.ndarray]:
    """(x, z) of the vector (x, 0, z) rotated by ``phi`` about +y (the hopper's plane is x-z)."""
    return np.cos(phi) * x + np.sin(phi) * z, -np.sin(phi) * x + np.cos(phi) * z


def _foot_site(qpos: np.ndarray) -> np.ndarray:
    """fancy_gym's ``foot_site`` ``[..., 3]`` by hand from ``qpos`` ``[..., 6]``: planar kinematics of
    gymnasium's hopper.xml (torso at (rootx, rootz); thigh 0.2 m below the torso's hinge; leg joint
    0.45 m down the thigh; foot joint 0.5 m down the leg; joint axes (0, -1, 0), the root's (0, 1, 0))
    and the site 0.06 m below the foot joint (fancy_gym's hopper_jump.xml: foot joint at
    (-0.065, 0, 0), site at (-0.065, 0, -0.06) in the foot body)."""
    x, z = qpos[..., 0], qpos[..., 1]
    phi0 = qpos[..., 2]
    phi1 = phi0 - qpos[..., 3]
    phi2 = phi1 - qpos[..., 4]
    phi3 = phi2 - qpos[..., 5]
    for phi, length in ((phi0, 0.2), (phi1, 0.45), (phi2, 0.5), (phi3, 0.06)):
        dx, dz = _rot_y(phi, 0.0, -length)
        x, z = x + dx, z + dz
    return np.stack([x, np.zeros_like(x), z], axis=-1)


@pytest.fixture(scope="module")
def episode():
    """Three episodes of a swinging joint-space trajectory (the PD law saturates at times): the env,
    its reset, the desired trajectories and the output."""
    env = HopperJumpEnv(batch_size=[3], seed=3, num_threads=1)
    start = env.reset()
    t = env.control_times.double()[None, :, None]
    freq = torch.tensor([1.0, 1.5, 2.5], dtype=torch.float64)[:, None, None]
    amp = torch.tensor([1.5, 1.0, 1.2], dtype=torch.float64)
    pos = start["init_pos"].double()[:, None] + amp * torch.sin(2 * np.pi * freq * t)
    vel = amp * 2 * np.pi * freq * torch.cos(2 * np.pi * freq * t)
    return env, start, pos.float(), vel.float(), env.run_episodes(pos.float(), vel.float())


def test_check_env_specs():
    env = HopperJumpEnv(batch_size=[3], seed=0, num_threads=1)
    check_env_specs(env)
    td = env.reset()
    assert td["context"].shape == (3, env.context_dim) == (3, 4)
    assert td["init_pos"].shape == td["init_vel"].shape == (3, env.num_dof) == (3, 3)
    assert td["observation"].shape == (3, env.obs_dim) == (3, 16)


def test_reference_constants():
    env = HopperJumpEnv(batch_size=[2], seed=0, num_threads=1)
    # fancy_gym: frame skip 4 on the 2 ms step, 250 steps: 2 s
    assert env.dt == pytest.approx(0.008) and env.num_steps == T and env.duration == pytest.approx(2.0)
    assert torch.allclose(env.control_times, 0.008 * torch.arange(1, T + 1, dtype=torch.float32))
    import gymnasium

    xml = Path(gymnasium.__file__).parent / "envs" / "mujoco" / "assets" / "hopper.xml"
    assert xml.is_file()  # the model comes from the installed package
    m = env.model
    assert m.nq == m.nv == 6 and m.nu == 3 and m.opt.timestep == 0.002
    assert np.allclose(m.actuator_gear[:, 0], 200.0) and np.allclose(m.actuator_ctrlrange, [[-1, 1]] * 3)


def test_reset_draws_the_reference_contexts():
    env = HopperJumpEnv(batch_size=[200], seed=1, num_threads=1)
    td = env.reset()
    ctx, init = td["context"].double().numpy(), td["init_pos"].double().numpy()
    # fancy_gym reset_model: qpos[3] ~ U(-0.5, 0), qpos[4] ~ U(-0.2, 0), qpos[5] ~ U(0, 0.785), goal x ~ U(0.3, 1.35)
    lo, hi = np.array([-0.5, -0.2, 0.0, 0.3]), np.array([0.0, 0.0, 0.785, 1.35])
    assert (ctx >= lo - 1e-6).all() and (ctx <= hi + 1e-6).all()
    assert (ctx.min(0) < lo + 0.1 * (hi - lo)).all() and (ctx.max(0) > hi - 0.1 * (hi - lo)).all()
    assert np.allclose(ctx[:, :3], init) and (td["init_vel"] == 0).all()
    obs = td["observation"].double().numpy()
    qpos0 = np.concatenate([np.zeros((200, 1)), np.full((200, 1), 1.5), np.zeros((200, 1)), init], axis=1)
    assert np.allclose(obs[:, :6], qpos0, atol=1e-6) and np.allclose(obs[:, 6:12], 0.0)
    goal = np.stack([ctx[:, 3], np.zeros(200), np.zeros(200)], axis=1)
    assert np.allclose(obs[:, 12:15], _foot_site(qpos0) - goal, atol=1e-5)
    assert np.allclose(obs[:, 15], ctx[:, 3])


def test_reward_by_hand_from_recorded_states(episode):
    env, start, pos_des, vel_des, out = episode
    qpos, qvel = out["qpos"].double().numpy(), out["qvel"].double().numpy()  # [N, T + 1, 6]
    assert np.allclose(qpos[:, 0, 3:6], start["init_pos"].double().numpy(), atol=1e-6)
    # the PD law of fancy_gym's default controller (p 1.0, d 0.1), clipped to the action space
    a = np.clip(1.0 * (pos_des.double().numpy() - qpos[:, :-1, 3:6]) + 0.1 * (vel_des.double().numpy() - qvel[:, :-1, 3:6]),
                -1.0, 1.0)
    assert np.allclose(out["action"].double().numpy(), a, atol=1e-4)
    assert (np.abs(a) == 1.0).mean() > 0.05  # the clip is exercised
    goal_x = start["context"][:, 3].double().numpy()[:, None]
    after = qpos[:, 1:]
    height = after[..., 1]  # the torso's origin is (rootx, rootz)
    foot = _foot_site(after)
    dist = np.sqrt((foot[..., 0] - goal_x) ** 2 + foot[..., 1] ** 2 + foot[..., 2] ** 2)
    state = np.concatenate([after[..., 2:], qvel[:, 1:]], axis=-1)
    healthy = (height > 0.5) & (np.abs(state) < 100).all(-1)
    # fancy/HopperJump-v0: 1.0 * (-3 dist + 3 height + healthy_reward 1.0 * healthy) - 1e-3 |a|^2
    reward = -3.0 * dist + 3.0 * height + 1.0 * healthy - 1e-3 * (a**2).sum(-1)
    assert np.allclose(out["reward"].double().numpy(), reward, atol=2e-4)
    assert np.allclose(out["foot_pos"][:, 1:].double().numpy(), foot, atol=1e-5)
    assert np.allclose(out["episode_return"].double().numpy(), reward.sum(-1), rtol=1e-4, atol=1e-2)
    assert np.array_equal(out["healthy"].numpy(), healthy)
    # observation: qpos, qvel clipped to 10, foot - goal, goal x
    obs = out["observation"].double().numpy()
    assert np.allclose(obs[:, 1:, :6], after, atol=1e-6) and np.allclose(obs[:, 1:, 6:12], np.clip(qvel[:, 1:], -10, 10))
    goal = np.concatenate([goal_x[..., None], np.zeros((3, 1, 2))], axis=-1)
    assert np.allclose(obs[:, 1:, 12:15], foot - goal, atol=1e-5)
    assert np.allclose(out["pos"].numpy(), out["qpos"][..., 3:6].numpy())
    assert not out["unstable"].any()
    assert np.array_equal(out["success"].numpy(), healthy[:, -1])


def test_max_height_is_the_recorded_torso_maximum(episode):
    env, start, pos_des, vel_des, out = episode
    heights = out["qpos"][:, 1:, 1].double()  # torso heights after every step
    assert torch.allclose(out["max_height"].double(), heights.amax(-1).clamp(min=0.0), atol=1e-6)
    assert torch.allclose(out["torso_pos"][..., 2], out["qpos"][..., 1], atol=1e-6)


def test_sharded_equals_unsharded():
    whole = HopperJumpEnv(batch_size=[4], seed=7, num_threads=1)
    shards = [HopperJumpEnv(batch_size=[2], seed=7, num_threads=1, shard=(o, 4)) for o in (0, 2)]
    td = whole.reset()
    parts = [s.reset() for s in shards]
    assert torch.equal(torch.cat([p["context"] for p in parts]), td["context"])
    for s in shards:
        assert torch.equal(s.batch_contexts, whole.batch_contexts)
    gen = torch.Generator().manual_seed(0)
    pos = td["init_pos"][:, None] + 0.5 * torch.randn(4, T, 3, generator=gen)
    vel = torch.randn(4, T, 3, generator=gen)
    out = whole.run_episodes(pos, vel)
    outs = [s.run_episodes(pos[o:o + 2], vel[o:o + 2]) for s, o in zip(shards, (0, 2))]
    for key in ("reward", "qpos", "max_height", "success", "observation"):
        assert torch.equal(torch.cat([o[key] for o in outs]), out[key]), key


def test_observation_context_is_the_reset_observation_for_every_shard_and_partial_reset():
    """``context="observation"`` (TCE_RL's policy input): the context is the 16-value observation at
    the reset, built by hand from the drawn start; each shard's and the whole batch's contexts agree
    (``batch_contexts`` comes from the start postures' kinematics, not from the shard's physics)."""
    whole = HopperJumpEnv(batch_size=[4], seed=7, num_threads=1, context="observation")
    shard = HopperJumpEnv(batch_size=[2], seed=7, num_threads=1, shard=(2, 4), context="observation")
    mask = HopperJumpEnv(batch_size=[4], seed=7, num_threads=1)
    assert whole.context_dim == 16 and mask.context_dim == 4
    td, part, drawn = whole.reset(), shard.reset(), mask.reset()["context"].double().numpy()
    ctx = td["context"].double().numpy()
    qpos0 = np.concatenate([np.zeros((4, 1)), np.full((4, 1), 1.5), np.zeros((4, 1)), drawn[:, :3]], axis=1)
    goal = np.stack([drawn[:, 3], np.zeros(4), np.zeros(4)], axis=1)
    assert np.allclose(ctx[:, :6], qpos0, atol=1e-6) and (ctx[:, 6:12] == 0).all()
    assert np.allclose(ctx[:, 12:15], _foot_site(qpos0) - goal, atol=1e-5) and np.allclose(ctx[:, 15], drawn[:, 3])
    assert torch.equal(td["context"], td["observation"])
    assert torch.equal(part["context"], td["context"][2:])
    assert torch.equal(whole.batch_contexts, td["context"]) and torch.equal(shard.batch_contexts, td["context"])
    # a partial reset redraws only the masked rows, whose contexts are their new observations
    # (the env's own answer: TorchRL's reset() fills the rows it did not reset from its input)
    again = whole._reset(TensorDict({"_reset": torch.tensor([[False], [True], [False], [False]])}, batch_size=[4]))
    assert torch.equal(again["context"], again["observation"]) and torch.equal(again["context"][0], td["context"][0])
    assert not torch.equal(again["context"][1], td["context"][1])
    # the episode's context stays its start's, not the state after the last step
    whole.reset()
    start = whole.reset()
    out = whole.run_episodes(start["init_pos"][:, None].expand(4, T, 3), torch.zeros(4, T, 3))
    assert torch.equal(out["context"], start["context"]) and torch.equal(out["context"], out["observation"][:, 0])
    check_env_specs(shard)
    with pytest.raises(ValueError, match=r"context must be one of \['mask', 'observation'\], got 'obs'"):
        HopperJumpEnv(context="obs")


def test_body_poses_and_capsules_are_mujocos_kinematics_of_the_recorded_states(episode):
    """``body_pos`` / ``body_quat`` are the frames MuJoCo's own kinematics give the recorded ``qpos``
    (a fresh MjData), and each capsule placed by the logged pose of its body lands where MuJoCo puts
    the geom: what the rerun and MCAP loggers draw is the hopper as simulated. The capsules' radii
    and half-lengths are those of gymnasium's hopper.xml (its ``fromto`` segments)."""
    import mujoco

    env, _, _, _, out = episode
    geoms = env.render_geoms()
    sizes = {g["name"]: tuple(g["size"]) for g in geoms}
    expected = {"torso_geom": (0.05, 0.2), "thigh_geom": (0.05, 0.225), "leg_geom": (0.04, 0.25),
                "foot_geom": (0.06, 0.195)}  # hopper.xml: 0.4, 0.45, 0.5 and 0.39 m long; no floor plane
    assert sizes.keys() == expected.keys() and all(sizes[k] == pytest.approx(v) for k, v in expected.items())
    assert {g["body"] for g in geoms} <= set(env.body_names) and env.body_names[0] == "world"
    data = mujoco.MjData(env.model)
    rot = np.zeros(9)
    for i, t in ((0, 0), (1, 100), (2, T)):
        data.qpos[:] = out["qpos"][i, t].double().numpy()
        mujoco.mj_kinematics(env.model, data)
        np.testing.assert_allclose(out["body_pos"][i, t].numpy(), data.xpos, atol=1e-5)
        np.testing.assert_allclose(out["body_quat"][i, t].numpy(), data.xquat, atol=1e-5)
        for g in geoms:
            b = env.body_names.index(g["body"])
            mujoco.mju_quat2Mat(rot, out["body_quat"][i, t, b].double().numpy())
            centre = out["body_pos"][i, t, b].double().numpy() + rot.reshape(3, 3) @ np.array(g["pos"])
            np.testing.assert_allclose(centre, data.geom_xpos[env.model.geom(g["name"]).id], atol=1e-5)


def test_nan_request_is_unstable_and_leaves_the_others_alone(episode):
    env, start, pos_des, vel_des, ref = episode
    bad = pos_des.clone()
    bad[1, 100:, 0] = float("nan")
    env.set_seed(3)
    env.reset()
    out = env.run_episodes(bad, vel_des)
    assert out["unstable"].tolist() == [False, True, False]
    for key in ("reward", "qpos", "max_height"):
        assert torch.equal(out[key][[0, 2]], ref[key][[0, 2]]), key
        assert torch.isfinite(out[key]).all()
    assert torch.equal(out["reward"][1, :100], ref["reward"][1, :100]) and (out["reward"][1, 100:] == 0).all()
    assert (out["qpos"][1, 100:] == out["qpos"][1, 100]).all()  # held from the failing step
    assert torch.isfinite(out["pos_des"]).all() and not out["success"][1]


def test_run_episodes_refuses_bad_shapes():
    env = HopperJumpEnv(batch_size=[2], seed=0, num_threads=1)
    env.reset()
    with pytest.raises(ValueError, match=r"pos_des must have shape \[N, T, D\] = \[2, 250, 3\]"):
        env.run_episodes(torch.zeros(2, 100, 3), torch.zeros(2, 100, 3))


def test_step_api_matches_run_episodes():
    env = HopperJumpEnv(batch_size=[2], seed=5, num_threads=1)
    td = env.reset()
    gen = torch.Generator().manual_seed(1)
    pos = td["init_pos"][:, None] + 0.4 * torch.randn(2, T, 3, generator=gen)
    vel = torch.randn(2, T, 3, generator=gen)
    out = env.run_episodes(pos, vel)
    env.set_seed(5)
    env.reset()
    rewards = []
    for t in range(T):
        step = env.step(td.set("action", torch.cat([pos[:, t], vel[:, t]], -1)))["next"]
        rewards.append(step["reward"][:, 0])
    assert torch.allclose(torch.stack(rewards, 1), out["reward"], atol=1e-6)
    assert step["done"].all()
    assert torch.allclose(env.episode_summary()["max_height"], out["max_height"])


@pytest.mark.parametrize("task, target, weights", [
    ("hopper_jump", "HopperJumpEnv", dict(sparse=False, height_weight=3.0, contact_weight=0.0, healthy_reward=1.0)),
    ("hopper_jump_sparse", "HopperJumpSparseEnv",
     dict(sparse=True, height_weight=10.0, contact_weight=2.0, healthy_reward=2.0)),
])
def test_hydra_task_config(task, target, weights):
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate

    from erl.run.config import register_configs

    register_configs()
    conf = Path(__file__).resolve().parents[2] / "conf"
    with initialize_config_dir(version_base="1.3", config_dir=str(conf)):
        cfg = compose("config", overrides=[f"task={task}"])
    assert cfg.task._target_ == f"tasks.hopper_jump.{target}"
    env = instantiate(cfg.task, batch_size=[2], seed=0)
    assert env.num_steps == T and {k: getattr(env, k) for k in weights} == weights


# ---------------------------------------------------------------------- the sparse variant
def _reference_contacts(qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
    """``[N, T]`` bool: fancy_gym's ``_is_floor_foot_contact`` of the recorded states after each step,
    by mujoco alone: each state replayed into a fresh MjData of gymnasium's hopper.xml, ``mj_forward``,
    and its contacts scanned for the ``floor`` - ``foot_geom`` pair."""
    import gymnasium
    import mujoco

    xml = Path(gymnasium.__file__).parent / "envs" / "mujoco" / "assets" / "hopper.xml"
    model = mujoco.MjModel.from_xml_path(str(xml))
    data = mujoco.MjData(model)
    floor = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    foot = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "foot_geom")
    n, steps = qpos.shape[0], qpos.shape[1] - 1
    found = np.zeros((n, steps), dtype=bool)
    for i in range(n):
        for t in range(steps):
            data.qpos[:], data.qvel[:] = qpos[i, t + 1], qvel[i, t + 1]
            mujoco.mj_forward(model, data)
            found[i, t] = any({int(c.geom1), int(c.geom2)} == {floor, foot} for c in data.contact[:data.ncon])
    return found


def _reference_landing(contact: np.ndarray, goal_dist: np.ndarray) -> tuple[list, np.ndarray]:
    """fancy_gym hopper_jump.py ``step``'s flags over one episode's per-step contacts ``[T]``:
    ``(contact_dist or None, has_left_floor [T])``, written as the reference's loop."""
    init_floor_contact = has_left_floor = contact_with_floor = False
    contact_dist, left = None, []
    for t in range(len(contact)):
        has_floor_contact = bool(contact[t]) if not contact_with_floor else False
        if not init_floor_contact:
            init_floor_contact = has_floor_contact
        if init_floor_contact and not has_left_floor:
            has_left_floor = not has_floor_contact
        if not contact_with_floor and has_left_floor:
            contact_with_floor = has_floor_contact
        if contact_dist is None and contact_with_floor:
            contact_dist = goal_dist[t]
        left.append(has_left_floor)
    return contact_dist, np.array(left)


def _jump(env, crouch, extend, jump_at: float) -> torch.Tensor:
    """A hand-made desired trajectory ``[T, 3]`` (rad): crouch from 0.1 s, extend at ``jump_at`` s, and
    bend the knees again for the landing 0.3 s later (held at zero velocity)."""
    t = env.control_times.double()
    pos = torch.zeros(T, 3, dtype=torch.float64)
    pos[t >= 0.1] = torch.tensor(crouch, dtype=torch.float64)
    pos[t >= jump_at] = torch.tensor(extend, dtype=torch.float64)
    pos[t >= jump_at + 0.3] = torch.tensor([-0.5, -0.5, 0.0], dtype=torch.float64)
    return pos


@pytest.fixture(scope="module")
def sparse_episode():
    """Three sparse episodes: two jumps that leave the floor and land, and one that holds the start
    posture (it falls onto its foot and stands, never leaving the floor)."""
    from tasks.hopper_jump import HopperJumpSparseEnv

    env = HopperJumpSparseEnv(batch_size=[3], seed=0, num_threads=1)
    start = env.reset()
    pos = torch.stack([_jump(env, [-2.2, -2.5, 1.0], [1.0, 1.0, -1.0], 0.4),
                       _jump(env, [-2.2, -1.5, 1.0], [1.0, 1.0, -1.0], 0.4),
                       start["init_pos"][2].double().expand(T, 3)]).float()
    vel = torch.zeros_like(pos)
    return env, start, pos, vel, env.run_episodes(pos, vel)


def test_sparse_check_env_specs_and_reference_weights():
    from tasks.hopper_jump import HopperJumpSparseEnv

    env = HopperJumpSparseEnv(batch_size=[2], seed=0, num_threads=1)
    check_env_specs(env)
    # fancy_gym registers HopperJumpSparse-v0 with HopperJumpEnv's constructor defaults
    assert env.sparse and (env.healthy_reward, env.contact_weight, env.height_weight) == (2.0, 2.0, 10.0)
    assert (env.dist_weight, env.ctrl_cost_weight) == (3.0, 1e-3)
    assert env.num_steps == T and env.context_dim == 4 and env.obs_dim == 16


def test_sparse_reward_by_hand_from_recorded_states_and_contacts(sparse_episode):
    env, start, pos_des, vel_des, out = sparse_episode
    qpos, qvel = out["qpos"].double().numpy(), out["qvel"].double().numpy()
    a = np.clip(1.0 * (pos_des.double().numpy() - qpos[:, :-1, 3:6]) + 0.1 * (vel_des.double().numpy() - qvel[:, :-1, 3:6]),
                -1.0, 1.0)
    goal_x = start["context"][:, 3].double().numpy()[:, None]
    after = qpos[:, 1:]
    foot = _foot_site(after)
    dist = np.sqrt((foot[..., 0] - goal_x) ** 2 + foot[..., 1] ** 2 + foot[..., 2] ** 2)  # [N, T]
    contact = _reference_contacts(qpos, qvel)
    state = np.concatenate([after[:, -1, 2:], qvel[:, -1]], axis=-1)
    healthy_last = (after[:, -1, 1] > 0.5) & (np.abs(state) < 100).all(-1)
    max_height = np.maximum(after[..., 1].max(-1), 0.0)  # the torso height, from 0 at the reset
    reward = -1e-3 * (a**2).sum(-1)  # the control cost at every step
    landed = []
    for i in range(3):
        contact_dist, left = _reference_landing(contact[i], dist[i])
        landed.append(contact_dist is not None)
        assert np.array_equal(out["has_left_floor"][i].numpy(), left), i
        # HopperJumpSparse-v0 at step 250: 1.0 * (-3 dist + 10 max_height - 2 (contact_dist or 5) + 2 healthy)
        reward[i, -1] += (-3.0 * dist[i, -1] + 10.0 * max_height[i] - 2.0 * (contact_dist or 5)
                          + 2.0 * float(healthy_last[i]))
        assert out["contact_dist"][i].item() == pytest.approx(contact_dist or 5.0, abs=1e-5)
    assert landed == [True, True, False]  # two jumps landed, the third never left the floor
    assert (max_height[:2] > 1.6).all()  # real jumps: above the 1.5 m start
    assert np.allclose(out["reward"].double().numpy(), reward, atol=2e-4)
    assert (out["reward"][:, :-1] <= 0).all() and (out["reward"][:, -1] > 1.0).all()
    assert np.allclose(out["max_height"].double().numpy(), max_height, atol=1e-6)
    assert np.allclose(out["goal_dist"].double().numpy(), dist[:, -1], atol=1e-5)
    assert out["contact_dist"][2].item() == 5.0  # never landed: the reward's 5 m


def test_sparse_sharded_equals_unsharded():
    from tasks.hopper_jump import HopperJumpSparseEnv

    whole = HopperJumpSparseEnv(batch_size=[4], seed=7, num_threads=1)
    shards = [HopperJumpSparseEnv(batch_size=[2], seed=7, num_threads=1, shard=(o, 4)) for o in (0, 2)]
    td = whole.reset()
    for s in shards:
        s.reset()
    pos = torch.stack([_jump(whole, [-2.2, -2.5, 1.0], [1.0, 1.0, -1.0], 0.4 + 0.05 * k) for k in range(4)]).float()
    vel = torch.zeros_like(pos)
    out = whole.run_episodes(pos, vel)
    outs = [s.run_episodes(pos[o:o + 2], vel[o:o + 2]) for s, o in zip(shards, (0, 2))]
    assert out["has_left_floor"].any(-1).all()
    for key in ("reward", "qpos", "max_height", "goal_dist", "contact_dist", "has_left_floor", "success"):
        assert torch.equal(torch.cat([o[key] for o in outs]), out[key]), key
    assert torch.equal(torch.cat([s.batch_contexts[o:o + 2] for s, o in zip(shards, (0, 2))]), td["context"])


def test_sparse_step_api_matches_run_episodes(sparse_episode):
    env, start, pos, vel, out = sparse_episode
    env.set_seed(0)
    td = env.reset()
    rewards = []
    for t in range(T):
        step = env.step(td.set("action", torch.cat([pos[:, t], vel[:, t]], -1)))["next"]
        rewards.append(step["reward"][:, 0])
    assert torch.allclose(torch.stack(rewards, 1), out["reward"], atol=1e-6) and step["done"].all()
    summary = env.episode_summary()
    assert set(summary) == set(env.summary_keys) == {"max_height", "goal_dist", "contact_dist"}
    for key in env.summary_keys:
        assert torch.allclose(summary[key], out[key]), key


def test_sparse_unstable_episode_gets_only_its_control_costs(sparse_episode):
    env, start, pos, vel, ref = sparse_episode
    bad = pos.clone()
    bad[0, 200:, 1] = float("inf")
    env.set_seed(0)
    env.reset()
    out = env.run_episodes(bad, vel)
    assert out["unstable"].tolist() == [True, False, False]
    assert torch.equal(out["reward"][1:], ref["reward"][1:]) and torch.equal(out["reward"][0, :200], ref["reward"][0, :200])
    assert (out["reward"][0, 200:] == 0).all()  # no step 250, no sparse reward
    for key in ("max_height", "goal_dist", "contact_dist"):
        assert torch.isfinite(out[key]).all(), key


def test_sparse_flag_refuses_non_bools():
    with pytest.raises(ValueError, match="sparse must be True or False, got 'yes'"):
        HopperJumpEnv(batch_size=[1], sparse="yes")
    with pytest.raises(ValueError, match="contact_weight must be a finite number, got nan"):
        HopperJumpEnv(batch_size=[1], contact_weight=float("nan"))


@pytest.mark.parametrize("sparse", [False, True])
def test_the_reward_event_is_declared_and_rides_in_the_collected_episodes(sparse):
    """Both hopper tasks declare has_left_floor as their reward event (what TCE_RL's make_mdp_reward
    reads for HopperJump tasks); the episodic env's rollout, which every collector returns, carries it
    ``[N, T]`` bool."""
    from erl.collect.episodic_env import EpisodicEnv
    from mp.prodmp import ProDMP
    from tasks.hopper_jump import HopperJumpSparseEnv
    from tasks.protocol import check_task

    env = (HopperJumpSparseEnv if sparse else HopperJumpEnv)(batch_size=[2], seed=1, num_threads=1)
    assert check_task(env).reward_event and env.reward_event_key == "has_left_floor"
    mp = ProDMP(num_dof=3, num_basis=3, duration=env.duration)
    episodic = EpisodicEnv(env, mp)
    assert episodic.observation_spec["rollout", "has_left_floor"].shape == (2, T)
    data = episodic.rollout(1, lambda td: td.set("action", torch.zeros(2, mp.num_params)))
    left = data["next", "rollout", "has_left_floor"][:, 0]
    assert left.shape == (2, T) and left.dtype == torch.bool


@pytest.mark.parametrize("key", ["max_height", "no_such_key"])
def test_a_reward_event_that_is_no_per_step_bool_is_refused(key):
    from tasks.protocol import check_task

    class Bad(HopperJumpEnv):
        reward_event_key = key

    with pytest.raises(TypeError, match=f"Bad.reward_event_key is '{key}'.*\\(\\(250,\\), torch.bool\\)"):
        check_task(Bad(batch_size=[1], num_threads=1))


def test_the_mp_capacity_benchmark_searches_every_arm():
    """benchmarks/hopper_mp_capacity.py builds each of its MPs as erl.train does and runs its search
    (one generation of four episodes here): a height per generation, none below the floor's reach."""
    import runpy

    script = Path(__file__).resolve().parents[2] / "benchmarks" / "hopper_mp_capacity.py"
    bench = runpy.run_path(str(script))
    for _, option, overrides in bench["ARMS"]:
        r = bench["search"](option, overrides, generations=1, population=4, elite=2, seed=0)
        assert len(r["elite_mean"]) == 1 and 0.5 < r["elite_mean"][0] <= r["best"] < 5.0, (option, overrides, r)
