"""ViaPointEnv: TorchRL specs, episodic = step-wise, reward and success by hand, no erl imports."""

import subprocess
import sys

import numpy as np
import pytest
import torch
from scipy.interpolate import CubicSpline
from torchrl.envs import check_env_specs

from tasks.via_point import ViaPointEnv

torch.set_num_threads(1)


@pytest.mark.parametrize("num_dof", [2, 7])
def test_check_env_specs(num_dof):
    env = ViaPointEnv(batch_size=[4], num_dof=num_dof, seed=0)
    check_env_specs(env)
    td = env.reset()
    assert td["context"].shape == (4, env.context_dim) == (4, num_dof + 1)
    assert td["init_pos"].shape == td["init_vel"].shape == (4, num_dof)
    assert td["observation"].shape == (4, env.obs_dim)
    assert torch.allclose(env.control_times, env.dt * torch.arange(1, env.num_steps + 1))
    assert env.duration == pytest.approx(env.num_steps * env.dt)


def test_run_episodes_equals_step_loop():
    env = ViaPointEnv(batch_size=[5], num_dof=3, seed=1, random_start=True)
    g = torch.Generator().manual_seed(0)
    pos = torch.randn(5, env.num_steps, 3, generator=g)
    vel = torch.randn(5, env.num_steps, 3, generator=g)
    env.set_seed(3)
    env.reset()
    out = env.run_episodes(pos, vel)
    env.set_seed(3)
    td = env.reset()
    obs, rew = [td["observation"]], []
    for t in range(env.num_steps):
        td["action"] = torch.cat([pos[:, t], vel[:, t]], -1)
        td = env.step(td)["next"]
        obs.append(td["observation"])
        rew.append(td["reward"][:, 0])
    assert torch.allclose(torch.stack(obs, 1), out["observation"], atol=1e-4)
    assert torch.allclose(torch.stack(rew, 1), out["reward"], atol=1e-5)
    assert out["done"][:, -1].all() and not out["done"][:, :-1].any()
    for key, shape in {"pos": (5, 101, 3), "vel": (5, 101, 3), "action": (5, 100, 3), "episode_return": (5,),
                       "success": (5,), "unstable": (5,), "context": (5, 4)}.items():
        assert tuple(out[key].shape) == shape, key


def test_reward_and_success_by_hand():
    """Reward recomputed from the returned states; a smooth spline through the via-point succeeds."""
    n = 16
    env = ViaPointEnv(batch_size=[n], num_dof=2, seed=2)
    td = env.reset()
    ctx = td["context"].numpy()
    t = env.control_times.numpy()
    pos = np.zeros((n, env.num_steps, 2))
    vel = np.zeros_like(pos)
    for i in range(n):
        tv = ctx[i, 2]
        via = ctx[i, :2]
        knots = np.array([0.0, tv, env.duration])
        spline = CubicSpline(knots, np.stack([np.zeros(2), via, via]), bc_type="clamped")
        pos[i], vel[i] = spline(t), spline(t, 1)
    out = env.run_episodes(torch.tensor(pos, dtype=torch.float32), torch.tensor(vel, dtype=torch.float32))
    # reward by hand: effort every step, via distance at the via step, final speed at the end
    q, dq = out["pos"].double(), out["vel"].double()
    torque = env.kp * (torch.tensor(pos) - q[:, :-1]) + env.kd * (torch.tensor(vel) - dq[:, :-1])
    ref = -env.action_weight * (torque**2).sum(-1) * env.dt
    step = np.rint(ctx[:, 2] / env.dt).astype(int)
    for i in range(n):
        ref[i, step[i] - 1] -= env.via_weight * (q[i, step[i]] - torch.tensor(ctx[i, :2]).double()).norm()
        ref[i, -1] -= env.stop_weight * dq[i, -1].norm()
    assert torch.allclose(out["reward"].double(), ref, atol=1e-4)
    assert torch.allclose(out["episode_return"].double(), ref.sum(-1), atol=1e-3)
    assert out["success"].float().mean() > 0.9, out["via_error"]
    # standing still fails (via-points are away from the start)
    env.reset()
    still = torch.zeros(n, env.num_steps, 2)
    assert not env.run_episodes(still, still)["success"].any()


def test_seeded_contexts_repeat():
    a = ViaPointEnv(batch_size=[3], seed=5).reset()["context"]
    b = ViaPointEnv(batch_size=[3], seed=5).reset()["context"]
    c = ViaPointEnv(batch_size=[3], seed=6).reset()["context"]
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_bad_shapes_raise():
    env = ViaPointEnv(batch_size=[2], num_dof=2)
    env.reset()
    with pytest.raises(ValueError, match="pos_des must have shape"):
        env.run_episodes(torch.zeros(2, 10, 2), torch.zeros(2, 10, 2))


def test_non_finite_targets_end_only_their_episodes():
    env = ViaPointEnv(batch_size=[3], seed=0)
    env.reset()
    pos = torch.zeros(3, env.num_steps, env.num_dof)
    vel = torch.zeros_like(pos)
    pos[1, 5, 0] = float("nan")
    vel[2, 0, 1] = float("inf")
    out = env.run_episodes(pos, vel)
    assert out["unstable"].tolist() == [False, True, True]
    assert all(torch.isfinite(v).all() for v in out.values() if v.is_floating_point())


def test_tasks_import_nothing_from_erl():
    code = "import sys, tasks.via_point; bad = [m for m in sys.modules if m == 'erl' or m.startswith('erl.')]; print(bad); sys.exit(bool(bad))"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr
