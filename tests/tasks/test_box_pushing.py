"""Tests of the box-pushing task: scene, kinematics, IK, rewards, env contract, robustness."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from tasks import BoxPushingEnv
from tasks.box_pushing import rewards as R
from tasks.box_pushing.ik import solve_ik
from tasks.box_pushing.model import ROBOT_PATH, load_model

# Franka's published limits and modified DH parameters (https://frankaemika.github.io/docs/
# control_parameters.html), re-typed here so the test does not read them from the package.
Q_MIN = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
Q_MAX = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
QD_MAX = np.array([2.175] * 4 + [2.61] * 3)
DH = [  # (a_{i-1}, d_i, alpha_{i-1}) in m, m, rad
    (0.0, 0.333, 0.0), (0.0, 0.0, -np.pi / 2), (0.0, 0.316, np.pi / 2), (0.0825, 0.0, np.pi / 2),
    (-0.0825, 0.384, -np.pi / 2), (0.0, 0.0, np.pi / 2), (0.088, 0.0, np.pi / 2),
]
FLANGE_D = 0.107
BASE = np.array([0.05, 0.0, 0.0])  # link0 in the scene (m)
ROD_TIP = 0.30  # flange to rod tip (m)


def dh_rod_tip(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rod tip position and axis from Craig's modified DH: T = Rx(alpha) Tx(a) Rz(q) Tz(d)."""

    def rx(a):
        c, s = math.cos(a), math.sin(a)
        return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])

    def rz(a):
        c, s = math.cos(a), math.sin(a)
        return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])

    def tr(x, y, z):
        t = np.eye(4)
        t[:3, 3] = (x, y, z)
        return t

    T = tr(*BASE)
    for (a, d, alpha), qi in zip(DH, q):
        T = T @ rx(alpha) @ tr(a, 0, 0) @ rz(qi) @ tr(0, 0, d)
    T = T @ tr(0, 0, FLANGE_D) @ tr(0, 0, ROD_TIP)  # the hand's yaw about z does not move the tip
    return T[:3, 3], T[:3, 2]


@pytest.fixture(scope="module")
def env4():
    env = BoxPushingEnv(batch_size=[4], reward="dense", seed=0)
    yield env
    env.close()


def hold(td, num_steps=100):
    pos = td["init_pos"][:, None].expand(-1, num_steps, -1).clone()
    return pos, torch.zeros_like(pos)


# ----------------------------------------------------------------------------------- scene


def test_scene_compiles_with_named_parts():
    robot = mujoco.MjModel.from_xml_path(str(ROBOT_PATH))
    assert robot.nq == 7 and robot.nu == 7
    model = load_model()
    assert model.opt.timestep == pytest.approx(0.002)
    assert model.opt.solver == mujoco.mjtSolver.mjSOL_NEWTON
    assert model.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    for i in range(1, 8):
        assert model.body(f"link{i}").id > 0
        j = model.joint(f"joint{i}").id
        np.testing.assert_allclose(model.jnt_range[j], [Q_MIN[i - 1], Q_MAX[i - 1]])
        a = model.actuator(f"actuator{i}").id
        assert model.actuator_ctrlrange[a, 1] == (87.0 if i <= 4 else 12.0)
    assert model.key("home").id == 0
    assert model.body_mass[model.body("box").id] == pytest.approx(2.0)
    goal = model.body("goal").id
    assert model.body_mocapid[goal] >= 0
    goal_geoms = np.flatnonzero(model.geom_bodyid == goal)
    assert goal_geoms.size == 5 and not model.geom_contype[goal_geoms].any()
    assert not model.geom_conaffinity[goal_geoms].any()
    rod = model.geom("rod_collision").id
    np.testing.assert_allclose(model.geom_size[rod, :2], [0.01, 0.15])
    # the home keyframe is the fixed start: rod tip 3 cm above the base plate of the box at (0.4, 0.3)
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    mujoco.mj_forward(model, data)
    np.testing.assert_allclose(data.site_xpos[model.site("rod_tip").id], [0.4, 0.3, 0.05], atol=2e-4)


def test_random_start_poses():
    env = BoxPushingEnv(batch_size=[16], random_start=True, seed=5)
    td = env.reset()
    ctx = td["context"].double()
    start = ctx[:, 4:8]
    assert ((start[:, 0] >= 0.3) & (start[:, 0] <= 0.6) & (start[:, 1].abs() <= 0.45)).all()
    torch.testing.assert_close(start[:, 2] ** 2 + start[:, 3] ** 2, torch.ones(16, dtype=torch.float64))
    torch.testing.assert_close(ctx[:, 8:].float(), td["init_pos"])
    assert ((ctx[:, :2] - start[:, :2]).norm(dim=1) >= 0.3).all()
    obs = td["observation"].double()
    box_pos, box_quat, tip = obs[:, 14:17], obs[:, 17:21], obs[:, 28:31]
    assert (box_pos[:, 2] - 0.01).abs().max() < 5e-4
    assert (box_pos[:, :2] - start[:, :2]).norm(dim=1).max() < 1e-3  # the settling did not move the box
    yaw = 2 * torch.atan2(box_quat[:, 3], box_quat[:, 0])
    torch.testing.assert_close(torch.stack([yaw.sin(), yaw.cos()], 1), start[:, 2:], atol=1e-3, rtol=0)
    assert (tip[:, :2] - box_pos[:, :2]).norm(dim=1).max() < 3e-3
    assert (tip[:, 2] - 0.05).abs().max() < 3e-3
    env.close()


def test_box_rests_on_table(env4):
    td = env4.reset()
    out = env4.run_episodes(*hold(td))
    box_pos = out["box_pos"].double()
    # resting height of the base plate's centre (0.01 m) within 0.5 mm, no drift
    assert (box_pos[..., 2] - 0.01).abs().max() < 5e-4
    assert (box_pos[:, -1, :2] - box_pos[:, 0, :2]).norm(dim=-1).max() < 1e-3
    d = env4._datas[0]
    box = env4.model.body("box").id
    table = env4.model.geom("table").id
    pen = [d.contact[k].dist for k in range(d.ncon)
           if table in (d.contact[k].geom1, d.contact[k].geom2)
           and box in (env4.model.geom_bodyid[d.contact[k].geom1], env4.model.geom_bodyid[d.contact[k].geom2])]
    assert pen and min(pen) > -1e-3  # sub-millimetre penetration
    # rod tip starts inside the open box, 3 cm above the base plate (top at 0.02 m)
    tip = out["rod_tip_pos"][:, 0].double()
    assert (tip[:, :2] - box_pos[:, 0, :2]).norm(dim=-1).max() < 2e-3
    assert tip[:, 2].sub(0.05).abs().max() < 2e-3


# ----------------------------------------------------------------------------------- kinematics


def test_forward_kinematics_matches_published_dh():
    model = load_model()
    data = mujoco.MjData(model)
    tip, rod = model.site("rod_tip").id, model.body("rod").id
    rng = np.random.default_rng(0)
    for q in rng.uniform(Q_MIN, Q_MAX, size=(50, 7)):
        data.qpos[:7] = q
        mujoco.mj_kinematics(model, data)
        p, z = dh_rod_tip(q)
        np.testing.assert_allclose(data.site_xpos[tip], p, atol=1e-9)
        np.testing.assert_allclose(data.xmat[rod].reshape(3, 3)[:, 2], z, atol=1e-9)


def test_ik_succeeds_over_random_box_poses():
    rng = np.random.default_rng(1)
    n = 200
    targets = np.column_stack([rng.uniform(0.3, 0.6, n), rng.uniform(-0.45, 0.45, n), np.full(n, 0.05)])
    q, ok = solve_ik(targets, rng=np.random.default_rng(0))
    assert ok.all()
    assert np.all((q >= Q_MIN) & (q <= Q_MAX))
    for qi, target in zip(q, targets):
        p, z = dh_rod_tip(qi)
        assert np.linalg.norm(p - target) < 2e-4
        assert np.arccos(np.clip(-z[2], -1, 1)) < 2e-3  # rod pointing straight down


# ----------------------------------------------------------------------------------- rewards


def _hand_reward(kind, qpos, qvel, box_pos, box_quat, goal_pos, goal_quat, tip, rod_z, a, last):
    """Independent re-derivation of the reward for one step (plain numpy, loops)."""
    pen = 0.0
    for j in range(7):
        pen -= max(qpos[j] - Q_MAX[j], 0.0) + max(Q_MIN[j] - qpos[j], 0.0) + max(abs(qvel[j]) - QD_MAX[j], 0.0)
    r = pen - 2.0 * min(max(np.linalg.norm(box_pos - tip), 0.05), 100.0)
    rho = math.acos(max(-1.0, min(1.0, -rod_z)))
    if rho > math.pi / 4:
        r -= rho / math.pi
    d = float(np.linalg.norm(box_pos - goal_pos))
    rot = 2.0 * math.acos(min(1.0, abs(float(np.dot(box_quat, goal_quat)))))
    effort = float(np.dot(a, a))
    if kind == "dense":
        return r - 3.5 * d - rot / math.pi - 0.0005 * effort
    r -= 0.02 * effort
    if last and kind == "temporal_sparse":
        r += -350.0 * d - 100.0 * rot / math.pi - 50.0 * float(np.linalg.norm(qvel))
    if last and kind == "temporal_spatial_sparse" and d < 0.1:
        r += 300.0 + min(max(-1050.0 * d, -100.0), 0.0) + min(max(-150.0 * rot / math.pi, -100.0), 0.0)
    return r


def _yaw(a):
    return np.array([math.cos(a / 2), 0.0, 0.0, math.sin(a / 2)])


FIXED_STATES = [
    # (qpos, qvel, box_pos, box_quat, goal_pos, goal_quat, tip, rod_z, a)
    (np.zeros(7) + [0, 0, 0, -1.5, 0, 1.5, 0], np.zeros(7), np.array([0.4, 0.3, 0.01]), _yaw(0.0),
     np.array([0.45, -0.1, 0.01]), _yaw(1.0), np.array([0.4, 0.3, 0.05]), -1.0, np.full(7, 0.5)),
    # joint limits and velocity limits violated, rod tilted by 60 degrees, tip far from the box
    (np.array([3.0, -1.8, 0, -0.01, 0, -0.1, 0]), np.array([2.5, 0, 0, -3.0, 0, 0, 2.7]),
     np.array([0.5, 0.0, 0.01]), _yaw(0.3), np.array([0.53, 0.02, 0.01]), _yaw(0.1),
     np.array([0.2, 0.1, 0.3]), -math.cos(math.radians(60)), np.array([10, -10, 3, 0, 1, 2, -4.0])),
    # near the goal (d < 0.05), small rotation error, quaternion sign flipped
    (np.zeros(7) + [0, 0, 0, -1.5, 0, 1.5, 0], np.full(7, 0.1), np.array([0.41, 0.2, 0.01]), -_yaw(0.2),
     np.array([0.43, 0.2, 0.01]), _yaw(0.0), np.array([0.41, 0.2, 0.05]), -0.99, np.zeros(7)),
]


@pytest.mark.parametrize("kind", R.REWARD_TYPES)
@pytest.mark.parametrize("last", [False, True])
def test_rewards_match_hand_computation(kind, last):
    for qpos, qvel, bp, bq, gp, gq, tip, rz, a in FIXED_STATES:
        got = R.compute_reward(kind, qpos=qpos, qvel=qvel, box_pos=bp, box_quat=bq, goal_pos=gp, goal_quat=gq,
                               rod_tip_pos=tip, rod_axis_z=np.array(rz), pd_torque=a, is_last=np.array(last))
        want = _hand_reward(kind, qpos, qvel, bp, bq, gp, gq, tip, rz, a, last)
        assert float(got) == pytest.approx(want, rel=1e-12, abs=1e-12)


def test_rewards_batched_equals_looped():
    cols = list(zip(*FIXED_STATES))
    batch = [np.stack([np.asarray(x, dtype=float) for x in c]) for c in cols]
    got = R.compute_reward("temporal_sparse", qpos=batch[0], qvel=batch[1], box_pos=batch[2], box_quat=batch[3],
                           goal_pos=batch[4], goal_quat=batch[5], rod_tip_pos=batch[6], rod_axis_z=batch[7],
                           pd_torque=batch[8], is_last=np.array([True, False, True]))
    want = [_hand_reward("temporal_sparse", *s, last) for s, last in zip(FIXED_STATES, [True, False, True])]
    np.testing.assert_allclose(got, want, rtol=1e-12)


@pytest.mark.parametrize("d, r, expected", [
    (0.0499, 0.1, True), (0.0501, 0.1, False), (0.01, 0.499, True), (0.01, 0.501, False), (0.0499, 0.499, True),
])
def test_success_edges(d, r, expected):
    box_pos = np.array([0.4 + d, 0.2, 0.01])
    goal_pos = np.array([0.4, 0.2, 0.01])
    ok = R.is_success(box_pos, _yaw(r), goal_pos, _yaw(0.0))
    assert bool(ok) is expected
    assert R.rotation_distance(_yaw(r), _yaw(0.0)) == pytest.approx(r)


@pytest.mark.parametrize("kind", R.REWARD_TYPES)
def test_env_rewards_match_hand_computation_on_its_states(kind):
    env = BoxPushingEnv(batch_size=[2], reward=kind, random_start=True, seed=3, num_threads=1)
    td = env.reset()
    t = env.control_times[None, :, None]
    pos = td["init_pos"][:, None] + 0.2 * torch.sin(2 * torch.pi * t / env.duration)
    out = env.run_episodes(pos, torch.zeros_like(pos))
    o = {k: v.double().numpy() for k, v in out.items() if v.dtype != torch.bool}
    for i in range(2):
        for s in (0, 50, 99):
            want = _hand_reward(kind, o["pos"][i, s + 1], o["vel"][i, s + 1], o["box_pos"][i, s + 1],
                                o["box_quat"][i, s + 1], o["goal_pos"][i], o["goal_quat"][i],
                                o["rod_tip_pos"][i, s + 1], o["rod_axis_z"][i, s + 1], o["pd_torque"][i, s],
                                s == 99)
            assert o["reward"][i, s] == pytest.approx(want, rel=1e-4, abs=1e-4)
        # the applied torque is the PD part plus gravity/Coriolis compensation, within the limits
        assert np.abs(o["pd_torque"][i]).max() <= 10.0 + 1e-5
    env.close()


def test_episode_metrics(env4):
    td = env4.reset()
    t = env4.control_times[None, :, None]
    pos = td["init_pos"][:, None] + 0.1 * torch.sin(2 * torch.pi * t / env4.duration)
    out = env4.run_episodes(pos, torch.zeros_like(pos))
    tau, pos = out["action"].double().numpy(), out["pos"].double().numpy()
    energy = sum(abs(tau[:, t] * (pos[:, t + 1] - pos[:, t])).sum(-1) for t in range(100))
    np.testing.assert_allclose(out["energy"].double().numpy(), energy, rtol=1e-4, atol=1e-9)
    jerk = ((pos[:, 3:] - 3 * pos[:, 2:-1] + 3 * pos[:, 1:-2] - pos[:, :-3]) / env4.dt**3) ** 2
    np.testing.assert_allclose(out["jerk"].double().numpy(), jerk.mean(axis=(1, 2)), rtol=1e-3, atol=1e-6)
    err = out["final_pos_error"].double().numpy()
    np.testing.assert_allclose(err, np.linalg.norm(out["box_pos"][:, -1].numpy() - out["goal_pos"].numpy(), axis=-1),
                               rtol=1e-5)


# ----------------------------------------------------------------------------------- env contract


def test_run_episodes_keys_and_shapes(env4):
    td = env4.reset()
    assert env4.context_dim == 4 and env4.obs_dim == 31 and env4.num_dof == 7 and env4.num_steps == 100
    assert env4.duration == pytest.approx(2.0) and env4.dt == pytest.approx(0.02)
    torch.testing.assert_close(env4.control_times, 0.02 * torch.arange(1, 101, dtype=torch.float32))
    assert td["context"].shape == (4, 4) and td["observation"].shape == (4, 31)
    assert td["init_pos"].shape == (4, 7) and td["init_vel"].shape == (4, 7)
    out = env4.run_episodes(*hold(td))
    B = len(env4.body_names)
    shapes = {
        "observation": (4, 101, 31), "reward": (4, 100), "done": (4, 100), "pos": (4, 101, 7), "vel": (4, 101, 7),
        "pos_des": (4, 100, 7), "vel_des": (4, 100, 7), "action": (4, 100, 7), "episode_return": (4,),
        "success": (4,), "unstable": (4,), "context": (4, 4), "box_pos": (4, 101, 3), "box_quat": (4, 101, 4),
        "goal_pos": (4, 3), "goal_quat": (4, 4), "rod_tip_pos": (4, 101, 3), "final_pos_error": (4,),
        "final_rot_error": (4,), "energy": (4,), "jerk": (4,), "body_pos": (4, 101, B, 3),
        "body_quat": (4, 101, B, 4),
    }
    for key, shape in shapes.items():
        assert out[key].shape == shape, key
    assert out["done"][:, -1].all() and not out["done"][:, :-1].any()
    torch.testing.assert_close(out["episode_return"], out["reward"].sum(1))
    torch.testing.assert_close(out["observation"][:, 0], td["observation"])
    # goal in the region, at least 0.3 m from the start box, context = (x, y, sin, cos) of the goal
    g = out["goal_pos"].double()
    assert ((g[:, 0] >= 0.3) & (g[:, 0] <= 0.6) & (g[:, 1].abs() <= 0.45)).all()
    assert ((g[:, :2] - torch.tensor([0.4, 0.3], dtype=torch.float64)).norm(dim=1) >= 0.3).all()
    yaw = 2 * torch.atan2(out["goal_quat"][:, 3], out["goal_quat"][:, 0])
    torch.testing.assert_close(td["context"], torch.stack([g[:, 0].float(), g[:, 1].float(), yaw.sin(), yaw.cos()], 1))


def test_render_hook(env4):
    assert env4.body_names[0] == "world" and "box" in env4.body_names and "rod" in env4.body_names
    geoms = env4.render_geoms()
    assert geoms and {g["type"] for g in geoms} <= {"box", "capsule", "cylinder", "sphere"}
    for g in geoms:
        assert g["body"] in env4.body_names
        assert len(g["pos"]) == 3 and len(g["quat"]) == 4 and len(g["rgba"]) == 4
    assert {g["body"] for g in geoms} >= {"box", "goal", "rod", "hand", "link4"}


def test_tracks_a_smooth_reference(env4):
    td = env4.reset()
    t = env4.control_times[None, :, None]
    amp = 0.03
    w = 2 * math.pi / env4.duration
    pos = td["init_pos"][:, None] + amp * (1 - torch.cos(w * t)) / 2
    vel = (amp * w * torch.sin(w * t) / 2).expand_as(pos)
    out = env4.run_episodes(pos, vel)
    err = (out["pos"][:, 1:] - pos).abs()
    assert not out["unstable"].any()
    assert err.max() < 0.05 and err.pow(2).mean().sqrt() < 0.015
    # holding still: error at the numerical noise level
    td = env4.reset()
    out = env4.run_episodes(*hold(td))
    assert (out["pos"] - td["init_pos"][:, None]).abs().max() < 1e-5


def test_same_seed_same_episodes():
    outs = []
    for threads in (1, 2):
        env = BoxPushingEnv(batch_size=[3], reward="temporal_sparse", random_start=True, seed=7, num_threads=threads)
        td = env.reset()
        t = env.control_times[None, :, None]
        pos = td["init_pos"][:, None] + 0.1 * torch.sin(2 * torch.pi * t / env.duration)
        outs.append((td, env.run_episodes(pos, torch.zeros_like(pos))))
        env.close()
    (td_a, a), (td_b, b) = outs
    assert (td_a == td_b).all()
    assert (a == b).all()
    assert td_a["context"].shape == (3, 15)
    other = BoxPushingEnv(batch_size=[3], random_start=True, seed=8)
    assert not torch.equal(other.reset()["context"], td_a["context"])


def test_step_api_matches_run_episodes():
    env = BoxPushingEnv(batch_size=[2], reward="dense", seed=2, num_threads=1)
    td = env.reset()
    pos, vel = hold(td)
    pos = pos + 0.05
    out = env.run_episodes(pos, vel)
    env.set_seed(2)
    td = env.reset()
    rewards = []
    for t in range(100):
        td["action"] = torch.cat([pos[:, t], vel[:, t]], dim=-1)
        td = env.step(td)
        rewards.append(td["next", "reward"][:, 0])
        td = td["next"]
    assert td["done"].all() and td["truncated"].all()
    torch.testing.assert_close(torch.stack(rewards, 1), out["reward"], rtol=1e-4, atol=1e-3)
    torch.testing.assert_close(td["observation"], out["observation"][:, -1], rtol=1e-4, atol=1e-4)
    env.close()


@pytest.mark.parametrize("case", ["friction_change", "unstable"])
def test_step_api_episode_summary_is_run_episodes_per_episode_values(case, tmp_path, monkeypatch):
    """episode_summary() after 100 steps: run_episodes' final errors, energy, jerk (and the change's
    time and factor) bit for bit, also for an env whose physics fails and holds its state."""
    monkeypatch.chdir(tmp_path)  # MuJoCo appends its warnings to MUJOCO_LOG.TXT in the cwd
    kw = dict(change="friction") if case == "friction_change" else {}
    env = BoxPushingEnv(batch_size=[3], seed=2, num_threads=1, **kw)
    td = env.reset()
    pos, vel = hold(td)
    pos = pos + 0.3 * torch.sin(torch.linspace(0, 3, 100)).view(1, 100, 1)
    if case == "unstable":
        pos[0] += 0.5
        env.model.opt.timestep = 0.5
    out = env.run_episodes(pos, vel)
    env.set_seed(2)
    env.reset()
    summaries = []
    for t in range(100):
        env.step(TensorDict({"action": torch.cat([pos[:, t], vel[:, t]], dim=-1)}, batch_size=[3]))
        summaries.append(env.episode_summary())
    if case == "unstable":
        assert out["unstable"].any()
    assert set(env.summary_keys) == {"final_pos_error", "final_rot_error", "energy", "jerk"} | (
        {"change_time", "change_factor"} if kw else set())
    for key in env.summary_keys:
        assert torch.equal(summaries[-1][key], out[key]), key
    # energy so far only grows (|τ Δq| per step), and is the hand sum of the first 50 steps at step 50
    energy = torch.stack([s["energy"] for s in summaries])
    assert (energy[1:] >= energy[:-1]).all()
    q, tau = out["pos"].double(), out["action"].double()
    by_hand = (tau[:, :50] * (q[:, 1:51] - q[:, :50])).abs().sum((1, 2))
    torch.testing.assert_close(energy[49].double(), by_hand, rtol=1e-5, atol=1e-6)
    env.close()


@pytest.mark.parametrize("kwargs", [dict(), dict(action_mode="torque"), dict(random_start=True, reward="temporal_sparse")])
def test_check_env_specs(kwargs):
    env = BoxPushingEnv(batch_size=[2], seed=0, **kwargs)
    check_env_specs(env)
    env.close()


# ----------------------------------------------------------------------------------- robustness


def test_absurd_torque_marks_unstable_without_nan(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo appends its warnings to MUJOCO_LOG.TXT in the cwd
    env = BoxPushingEnv(batch_size=[2], action_mode="torque", clip_torque=False, seed=0, num_threads=1)
    td = env.reset()
    start = td["observation"].clone()
    action = torch.zeros(2, 7)
    action[0] = 1e8
    td["action"] = action
    nxt = env.step(td)["next"]
    assert torch.isfinite(nxt["observation"]).all()
    assert nxt["reward"][0, 0] == R.UNSTABLE_PENALTY and nxt["done"][0, 0] and nxt["terminated"][0, 0]
    assert not nxt["done"][1, 0] and nxt["reward"][1, 0] > -100
    torch.testing.assert_close(nxt["observation"][0], start[0])  # rolled back to the last finite state
    nxt["action"] = action
    again = env.step(nxt)["next"]
    assert again["reward"][0, 0] == 0.0 and again["done"][0, 0]
    env.close()


def test_unstable_episode_is_cut_not_crashing(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo appends its warnings to MUJOCO_LOG.TXT in the cwd
    env = BoxPushingEnv(batch_size=[3], seed=0, num_threads=1)
    td = env.reset()
    env.model.opt.timestep = 0.5  # make the integrator blow up: a stand-in for a physics failure
    pos, vel = hold(td)
    out = env.run_episodes(pos + 0.5, vel)
    env.model.opt.timestep = 0.002
    assert out["unstable"].all() and not out["success"].any()
    for key in ("observation", "reward", "pos", "vel", "body_pos", "energy", "jerk"):
        assert torch.isfinite(out[key]).all(), key
    first = out["reward"].eq(R.UNSTABLE_PENALTY).float().argmax(1)
    for i, s in enumerate(first.tolist()):
        assert out["reward"][i, s] == R.UNSTABLE_PENALTY and (out["reward"][i, s + 1:] == 0).all()
        assert out["done"][i, s:].all()
    # the env recovers on reset
    td = env.reset()
    out = env.run_episodes(*hold(td))
    assert not out["unstable"].any()
    env.close()


@pytest.mark.parametrize("kwargs, match", [
    (dict(reward="sparse"), "reward must be one of"),
    (dict(batch_size=[2, 3]), "batch_size must be 1-D"),
    (dict(batch_size=[]), "batch_size must be 1-D"),
    (dict(batch_size=[0]), "N >= 1"),
    (dict(action_mode="velocity"), "action_mode must be one of"),
    (dict(num_threads=0), "num_threads"),
])
def test_bad_constructor_arguments(kwargs, match):
    args = dict(batch_size=[2])
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        BoxPushingEnv(**args)


def test_bad_episode_and_step_inputs(env4):
    td = env4.reset()
    pos, vel = hold(td)
    with pytest.raises(ValueError, match=r"pos_des must have shape \[4, 100, 7\]"):
        env4.run_episodes(pos[:, :50], vel)
    with pytest.raises(ValueError, match=r"vel_des must have shape"):
        env4.run_episodes(pos, vel[..., :6])
    td["action"] = torch.zeros(4, 7)
    with pytest.raises(ValueError, match=r"action \(pd mode\) must have shape \[4, 14\]"):
        env4.step(td)
    env4.run_episodes(pos, vel)
    with pytest.raises(RuntimeError, match="call reset"):
        env4.run_episodes(pos, vel)


# ----------------------------------------------------------------------------------- batched physics


def _reference_episodes(env, pos_des, vel_des, states, models, change=None):
    """The episodes of ``env`` by a plain loop of ``mj_step1`` / ``mj_step2`` over one ``MjData`` per env
    (the PD law of docs/interfaces.md written out per env), from the integration ``states`` of the reset."""
    from tasks.box_pushing.model import KD, KP, NUM_SUBSTEPS, PD_TORQUE_LIMIT, TAU_MAX

    n, T = pos_des.shape[:2]
    qpos, qvel, tau = np.zeros((n, T + 1, 7)), np.zeros((n, T + 1, 7)), np.zeros((n, T, 7))
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    for i in range(n):
        m = models[i]
        d = mujoco.MjData(m)
        mujoco.mj_setState(m, d, states[i], spec)
        for t in range(T + 1):
            if change is not None and t == change.step[i]:
                geoms = [m.geom("table").id, m.geom("box_base").id]
                m.geom_friction[geoms, 0] *= change.value[i]
            mujoco.mj_step1(m, d)
            qpos[i, t], qvel[i, t] = d.qpos[:7], d.qvel[:7]
            if t == T:
                break
            a = np.clip(KP * (pos_des[i, t] - d.qpos[:7]) + KD * (vel_des[i, t] - d.qvel[:7]), -PD_TORQUE_LIMIT,
                        PD_TORQUE_LIMIT)
            tau[i, t] = np.clip(a + d.qfrc_bias[:7], -TAU_MAX, TAU_MAX)
            d.ctrl[:] = tau[i, t]
            mujoco.mj_step2(m, d)
            mujoco.mj_step(m, d, nstep=NUM_SUBSTEPS - 1)
    return qpos, qvel, tau


@pytest.mark.parametrize("change, threads", [("none", 1), ("none", 2), ("friction", 2)])
def test_batched_episodes_equal_a_loop_over_one_mjdata_per_env(change, threads):
    """run_episodes steps all envs in MuJoCo's batch (mujoco.batch.Batch): bit for bit what a per-env
    mj_step1/mj_step2 loop gives, on any thread count, with a physics change mid-episode too."""
    import copy

    env = BoxPushingEnv(batch_size=[4], random_start=True, seed=2, num_threads=threads, change=change)
    g = torch.Generator().manual_seed(1)
    for _ in range(2):  # the second episode reuses the batch
        td = env.reset()
        states = []
        for i, d in enumerate(env._datas):
            s = np.empty(mujoco.mj_stateSize(env.model, mujoco.mjtState.mjSTATE_INTEGRATION))
            mujoco.mj_getState(env._models[i], d, s, mujoco.mjtState.mjSTATE_INTEGRATION)
            states.append(s)
        models = [copy.deepcopy(m) for m in env._models]  # the change edits the env's own copies
        pos = (td["init_pos"].double()[:, None] + 0.03 * torch.randn(4, 100, 7, generator=g, dtype=torch.float64)
               .cumsum(1))
        vel = torch.randn(4, 100, 7, generator=g, dtype=torch.float64)
        out = env.run_episodes(pos, vel)
        qpos, qvel, tau = _reference_episodes(env, pos.numpy(), vel.numpy(), states, models, env._change)
        assert not out["unstable"].any()
        assert torch.equal(out["pos"], torch.as_tensor(qpos, dtype=torch.float32))
        assert torch.equal(out["vel"], torch.as_tensor(qvel, dtype=torch.float32))
        assert torch.equal(out["action"], torch.as_tensor(tau, dtype=torch.float32))
        # the envs' MjData hold the final states (for the step-level API and rendering)
        np.testing.assert_array_equal(np.stack([d.qpos[:7] for d in env._datas]), qpos[:, -1])
    env.close()


def test_batched_episodes_follow_edits_of_the_model(tmp_path, monkeypatch):
    """The batch runs on the env's model as it is at each run_episodes (not a copy made once)."""
    monkeypatch.chdir(tmp_path)  # MuJoCo appends its warnings to MUJOCO_LOG.TXT in the cwd
    env = BoxPushingEnv(batch_size=[2], seed=0, num_threads=1)
    first = env.run_episodes(*hold(env.reset()))
    env.model.opt.timestep = 0.5
    assert env.run_episodes(*(p + 0.5 for p in hold(env.reset())))["unstable"].all()
    env.model.opt.timestep = 0.002
    again = env.run_episodes(*hold(env.reset()))
    assert not again["unstable"].any()
    env.close()
    assert first["pos"].shape == again["pos"].shape


def test_step_api_equals_a_loop_over_one_mjdata_per_env_with_partial_resets():
    """step() runs the active envs' substeps in the batch too: bit for bit the per-env loop, for an
    env that runs through and for one reset mid-way (its state enters the batch again), and the
    readers (joint_state, success) and the MjData after the episode see the same states."""
    import copy

    env = BoxPushingEnv(batch_size=[3], seed=0, num_threads=2, change="friction")
    td = env.reset()
    spec = mujoco.mjtState.mjSTATE_INTEGRATION

    def states():
        out = []
        for i, d in enumerate(env._datas):
            s = np.empty(mujoco.mj_stateSize(env.model, spec))
            mujoco.mj_getState(env._models[i], d, s, spec)
            out.append(s)
        return out

    start, models, change = states(), [copy.deepcopy(m) for m in env._models], copy.deepcopy(env._change)
    g = torch.Generator().manual_seed(4)
    pos = td["init_pos"].double()[:, None] + 0.03 * torch.randn(3, 100, 7, generator=g, dtype=torch.float64).cumsum(1)
    vel = torch.randn(3, 100, 7, generator=g, dtype=torch.float64)
    t_env = np.zeros(3, dtype=int)
    seen = [[] for _ in range(3)]
    for k in range(130):
        if k == 40:  # env 1 starts a new episode from its own reset state
            reset = env.reset(TensorDict({"_reset": torch.tensor([[False], [True], [False]])}, batch_size=[3]))
            start1, models1, change1 = states()[1], copy.deepcopy(env._models[1]), copy.deepcopy(env._change)
            pos1 = reset["init_pos"][1].double() + 0.03 * torch.randn(100, 7, generator=g, dtype=torch.float64).cumsum(0)
            pos[1], t_env[1] = pos1, 0
            seen[1] = []
            td = reset
        idx = np.minimum(t_env, 99)
        td["action"] = torch.cat([pos[torch.arange(3), idx], vel[torch.arange(3), idx]], -1).float()
        td = env.step(td)["next"]
        q, _ = env.joint_state()
        for i in range(3):
            if t_env[i] < 100:
                seen[i].append(q[i].numpy().copy())
                np.testing.assert_array_equal(td["observation"][i, :7].numpy(), q[i].float().numpy())
        t_env += 1
    # the actions the envs received (float32, as sent) drive the reference
    act_pos, act_vel = pos.float().double().numpy(), vel.float().double().numpy()
    ref_q, _, _ = _reference_episodes(env, act_pos[[0, 2]], act_vel[[0, 2]], [start[0], start[2]],
                                      [models[0], models[2]], _Rows(change, [0, 2]))
    np.testing.assert_array_equal(np.stack(seen[0]), ref_q[0, 1:])
    np.testing.assert_array_equal(np.stack(seen[2]), ref_q[1, 1:])
    np.testing.assert_array_equal(env._datas[0].qpos[:7], ref_q[0, -1])  # left the batch at the end
    ref1, _, _ = _reference_episodes(env, act_pos[[1]], act_vel[[1]], [start1], [models1], _Rows(change1, [1]))
    np.testing.assert_array_equal(np.stack(seen[1][:90]), ref1[0, 1:91])
    env.close()


class _Rows:
    """The change steps and factors of some envs (for _reference_episodes)."""

    def __init__(self, change, rows):
        self.step, self.value = change.step[rows], change.value[rows]
