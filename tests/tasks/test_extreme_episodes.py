"""One episode with an extreme desired trajectory or extreme MP weights (3e38, 1e300, inf, NaN) is
flagged ``unstable`` with finite outputs, as a physics failure is; every other episode of the batch
is bit for bit the episode of a batch without it."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from erl.collect.episodic_env import EpisodicEnv
from mp import BMP
from tasks.box_pushing import BoxPushingEnv
from tasks.box_pushing import rewards as R
from tasks.via_point import ViaPointEnv

torch.set_num_threads(1)

EXTREME = {"3e38": 3e38, "1e300": 1e300, "inf": float("inf"), "-inf": float("-inf"), "nan": float("nan")}
BAD, OTHERS = 1, [0, 2, 3]


@pytest.fixture(scope="module")
def box():
    env = BoxPushingEnv(batch_size=[4], seed=0, num_threads=2)
    yield env
    env.close()


@pytest.fixture(scope="module")
def box_ref(box):
    """The reference batch: every episode's desired trajectory ordinary."""
    ref = _run_box(box)
    assert not ref["unstable"].any()
    return ref


def _desired(td, num_steps):
    """A moving desired trajectory from the start posture, float64 (so 1e300 stays 1e300)."""
    pos = td["init_pos"].double()[:, None].expand(-1, num_steps, -1).clone()
    wave = 0.2 * torch.sin(torch.linspace(0, 3, num_steps, dtype=torch.float64)).view(1, num_steps, 1)
    return pos + wave, torch.zeros_like(pos)


def _run_box(env, edit=None):
    env.set_seed(0)
    pos, vel = _desired(env.reset(), env.num_steps)
    if edit is not None:
        edit(pos, vel)
    return env.run_episodes(pos, vel)


def _assert_flagged_and_finite(out, ref, fail_step=0, penalty=R.UNSTABLE_PENALTY):
    assert out["unstable"].tolist() == [i == BAD for i in range(4)]
    assert not out["success"][BAD]
    for key, value in out.items():
        if value.is_floating_point():
            assert torch.isfinite(value).all(), key
    for key in out.keys():  # the other episodes: bit for bit those of the batch without the extreme one
        assert torch.equal(out[key][OTHERS], ref[key][OTHERS]), key
    if penalty is not None:
        assert out["reward"][BAD, fail_step] == penalty
        assert (out["reward"][BAD, fail_step + 1:] == 0).all()
        assert out["done"][BAD, fail_step:].all() and not out["done"][BAD, :fail_step].any()


@pytest.mark.parametrize("which", ["pos_des", "vel_des"])
@pytest.mark.parametrize("name", list(EXTREME))
def test_box_pushing_extreme_desired_episode_is_unstable_alone(box, box_ref, name, which):
    ref = box_ref

    def edit(pos, vel):
        (pos if which == "pos_des" else vel)[BAD] = EXTREME[name]

    out = _run_box(box, edit)
    _assert_flagged_and_finite(out, ref)
    # the episode holds its start state, as a physics failure at its first step does
    assert (out["pos"][BAD] == out["pos"][BAD, :1]).all() and (out["action"][BAD] == 0).all()
    # what float32 can hold of the request is reported as given, the rest as the held state
    given = torch.tensor(EXTREME[name], dtype=torch.float64).float()
    if torch.isfinite(given):
        assert (out[which][BAD] == given).all()
    elif which == "pos_des":
        assert torch.equal(out["pos_des"][BAD], out["pos"][BAD, :-1])
    else:
        assert (out["vel_des"][BAD] == 0).all()


def test_box_pushing_extreme_step_mid_episode_fails_there(box, box_ref):
    """Extreme at one control step only: the episode is the reference one until then, fails there."""
    ref = box_ref
    s = 40

    def edit(pos, vel):
        pos[BAD, s, 3] = float("nan")

    out = _run_box(box, edit)
    _assert_flagged_and_finite(out, ref, fail_step=s)
    assert torch.equal(out["reward"][BAD, :s], ref["reward"][BAD, :s])
    assert torch.equal(out["pos"][BAD, :s + 1], ref["pos"][BAD, :s + 1])
    assert (out["pos"][BAD, s:] == out["pos"][BAD, s]).all()  # held from the failing step on
    assert torch.equal(out["pos_des"][BAD, :s], ref["pos_des"][BAD, :s])
    assert out["pos_des"][BAD, s, 3] == out["pos"][BAD, s, 3]


@pytest.mark.parametrize("name", ["1e300", "nan"])
def test_box_pushing_extreme_step_action_is_unstable_alone(box, name):
    """The step-level API: an env given an extreme "pd" action fails at that step and holds its
    state; the others step as they would without it."""
    box.set_seed(0)
    td = box.reset()
    action = torch.cat([td["init_pos"].double() + 0.1, torch.zeros(4, 7, dtype=torch.float64)], dim=-1)
    ref = box.step(td.clone().set("action", action))["next"]
    box.set_seed(0)
    td = box.reset()
    bad = action.clone()
    bad[BAD, 2] = EXTREME[name]
    nxt = box.step(td.clone().set("action", bad))["next"]
    for key in ("observation", "reward", "done", "terminated"):
        assert torch.isfinite(nxt[key].float()).all(), key
        assert torch.equal(nxt[key][OTHERS], ref[key][OTHERS]), key
    assert nxt["reward"][BAD, 0] == R.UNSTABLE_PENALTY and nxt["terminated"][BAD, 0]
    assert torch.equal(nxt["observation"][BAD], td["observation"][BAD])  # held
    box.step(nxt.set("action", action))  # the env stays ended; the others go on
    summary = box.episode_summary()
    assert all(torch.isfinite(v).all() for v in summary.values())


def _weights_run(env, mp, weights):
    env.set_seed(0)
    start = env.reset()
    return env.step(start.set("action", weights))["next"]


@pytest.mark.parametrize("name", ["3e38", "inf", "nan"])
def test_box_pushing_extreme_weights_through_the_episodic_env(name):
    task = BoxPushingEnv(batch_size=[4], seed=0, num_threads=2)
    mp = BMP(task.num_dof, 6, 3, duration=task.duration, start="pos+vel", end="vel")
    env = EpisodicEnv(task, mp)
    weights = 0.1 * torch.randn(4, mp.num_params, generator=torch.Generator().manual_seed(0))
    ref = _weights_run(env, mp, weights)
    bad = weights.clone()
    bad[BAD, 5] = EXTREME[name]
    out = _weights_run(env, mp, bad)
    _assert_flagged_and_finite(out["rollout"], ref["rollout"])
    assert torch.isfinite(out["reward"]).all()
    assert torch.equal(out["reward"][OTHERS], ref["reward"][OTHERS])
    task.close()


# ----------------------------------------------------------------------------------- via point


def _run_via(env, edit=None):
    env.set_seed(0)
    td = env.reset()
    pos, vel = _desired(td, env.num_steps)
    if edit is not None:
        edit(pos, vel)
    return env.run_episodes(pos, vel)


@pytest.mark.parametrize("which", ["pos_des", "vel_des"])
@pytest.mark.parametrize("name", list(EXTREME))
def test_via_point_extreme_desired_episode_is_unstable_alone(name, which):
    env = ViaPointEnv(batch_size=[4], seed=0)
    ref = _run_via(env)
    assert not ref["unstable"].any()

    def edit(pos, vel):
        (pos if which == "pos_des" else vel)[BAD] = EXTREME[name]

    out = _run_via(env, edit)
    _assert_flagged_and_finite(out, ref, penalty=None)
    # held at its start, charged the task's instability return (-10 spread over the steps)
    assert (out["pos"][BAD] == out["pos"][BAD, :1]).all() and (out["action"][BAD] == 0).all()
    torch.testing.assert_close(out["episode_return"][BAD], torch.tensor(-10.0))


@pytest.mark.parametrize("name", ["3e38", "inf", "nan"])
def test_via_point_extreme_weights_through_the_episodic_env(name):
    task = ViaPointEnv(batch_size=[4], seed=0)
    mp = BMP(task.num_dof, 9, 3, duration=task.duration, start="pos+vel", end="vel")
    env = EpisodicEnv(task, mp)
    weights = torch.randn(4, mp.num_params, generator=torch.Generator().manual_seed(0))
    ref = _weights_run(env, mp, weights)
    bad = weights.clone()
    bad[BAD, 3] = EXTREME[name]
    out = _weights_run(env, mp, bad)
    _assert_flagged_and_finite(out["rollout"], ref["rollout"], penalty=None)
    assert torch.equal(out["reward"][OTHERS], ref["reward"][OTHERS])
