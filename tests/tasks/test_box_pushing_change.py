"""Box pushing with a mid-episode change of the box's friction or mass: the episode equals the
unchanged task's up to the change, the change takes effect at its drawn step and only in its env,
a reset restores the scene, draws are reproducible and shard-consistent, bad settings raise."""

import mujoco
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from tasks.box_pushing import BoxPushingEnv
from tasks.box_pushing.model import CONTROL_DT


def _push(env, seed=0):
    """A desired trajectory that moves the rod through the box's region (it hits the box)."""
    td = env.reset()
    n = env.num_envs
    g = torch.Generator().manual_seed(seed)
    drift = torch.cumsum(0.02 * torch.randn(n, 100, 7, generator=g), 1)
    return td["init_pos"][:, None] + drift, torch.zeros(n, 100, 7)


@pytest.mark.parametrize("change", ["friction", "mass"])
def test_change_happens_at_its_step_and_only_there(change):
    plain = BoxPushingEnv(batch_size=[4], seed=1, num_threads=1)
    changed = BoxPushingEnv(batch_size=[4], seed=1, num_threads=1, change=change, change_steps=(10, 60),
                            change_factor=(0.1, 0.2))
    pos, vel = _push(plain)
    pos_c, vel_c = _push(changed)
    assert torch.equal(pos, pos_c)  # the same goals and start: draws come after the goals
    a, b = plain.run_episodes(pos, vel), changed.run_episodes(pos, vel)
    steps = (b["change_time"] / CONTROL_DT).round().long()
    assert ((steps >= 10) & (steps <= 60)).all()
    assert ((b["change_factor"] >= 0.1 - 1e-7) & (b["change_factor"] <= 0.2 + 1e-7)).all()
    for i in range(4):  # bit for bit up to the change step's state, the scene changed from there
        s = int(steps[i])
        assert torch.equal(a["observation"][i, : s + 1], b["observation"][i, : s + 1])
    m, base, box = changed._models[0], plain.model, changed._idx.box_body
    if change == "friction":
        table = base.geom("table").id
        assert m.geom_friction[table, 0] == pytest.approx(base.geom_friction[table, 0] * float(b["change_factor"][0]))
        assert m.geom_friction[table, 1:].tolist() == base.geom_friction[table, 1:].tolist()
    else:
        f = float(b["change_factor"][0])
        assert m.body_mass[box] == pytest.approx(base.body_mass[box] * f)
        assert m.body_subtreemass[box] == pytest.approx(base.body_subtreemass[box] * f)  # mj_setConst ran
    assert changed.model.body_mass[box] == base.body_mass[box]  # the shared model is not touched
    changed.reset()  # a reset restores the scene before the next episode's change
    for name in ("geom_friction", "body_mass", "body_inertia", "body_subtreemass"):
        assert np.array_equal(getattr(changed._models[0], name), getattr(base, name)), name


def test_step_api_changes_at_the_same_step():
    env = BoxPushingEnv(batch_size=[2], seed=3, num_threads=1, change="mass", change_steps=(5, 5),
                        change_factor=(3.0, 3.0))
    td = env.reset()
    box = env._idx.box_body
    base = env.model.body_mass[box]
    action = torch.cat([td["init_pos"], torch.zeros(2, 7)], -1)
    for t in range(8):
        assert env._models[1].body_mass[box] == pytest.approx(base * (3.0 if t > 5 else 1.0)), t
        env.step(TensorDict({"action": action}, batch_size=[2]))
    assert env._models[1].body_mass[box] == pytest.approx(3 * base)


def test_draws_are_reproducible_and_shards_agree():
    full = BoxPushingEnv(batch_size=[6], seed=7, num_threads=1, change="friction")
    full.reset()
    again = BoxPushingEnv(batch_size=[6], seed=7, num_threads=1, change="friction")
    again.reset()
    assert np.array_equal(full._change.step, again._change.step)
    assert np.array_equal(full._change.value, again._change.value)
    shard = BoxPushingEnv(batch_size=[2], seed=7, num_threads=1, change="friction", shard=(2, 6))
    shard.reset()
    assert np.array_equal(shard._change.step, full._change.step[2:4])
    assert np.array_equal(shard._change.value, full._change.value[2:4])
    spec = full.episode_spec()
    assert spec["change_time"] == ((), torch.float32) and "change_time" not in BoxPushingEnv(batch_size=[1]).episode_spec()


@pytest.mark.parametrize("kwargs,match", [
    ({"change": "gravity"}, "change must be one of \\['none', 'friction', 'mass'\\]"),
    ({"change": "mass", "change_steps": (50, 20)}, "change_steps must be \\(first, last\\)"),
    ({"change": "mass", "change_steps": (0, 100)}, "< 100"),
    ({"change": "friction", "change_factor": (0.0, 1.0)}, "0 < low <= high"),
    ({"change": "friction", "change_factor": "big"}, "pairs of numbers"),
])
def test_bad_change_settings_name_the_value(kwargs, match):
    with pytest.raises(ValueError, match=match):
        BoxPushingEnv(batch_size=[1], **kwargs)
