"""erl.logging knows no task: what a task draws comes from its ``render_spec``. The via-point task
logs its episodes to rerun and MCAP with nothing in erl/logging about it."""

from pathlib import Path

import numpy as np
import pytest
import torch

from episode_fixtures import synthetic_episodes
from erl.logging import McapLogger, RerunLogger, read_mcap, read_rrd
from erl.logging.episode import Scene, check_render_spec
from erl.logging.rerun_logger import rollout_path
from tasks.via_point import ViaPointEnv

ROOT = Path(__file__).resolve().parents[2]
N, T = 3, 100


@pytest.fixture(scope="module")
def via_point_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("via_point_logs")
    env = ViaPointEnv(batch_size=[N], num_dof=2, num_via=2, seed=1)
    start = env.reset()
    g = torch.Generator().manual_seed(2)
    pos = start["init_pos"][:, None] + 0.3 * torch.randn(N, T, 2, generator=g).cumsum(1) / T**0.5
    out = env.run_episodes(pos, torch.gradient(pos, dim=1)[0] / env.dt)
    for logger in (RerunLogger(run_dir, log_every=1, num_episodes=N, dt=env.dt),
                   McapLogger(run_dir, log_every=1, num_episodes=N, dt=env.dt)):
        assert logger.log_episodes(0, out, render=env.render_spec)
        logger.close()
    return run_dir, out, env


def test_via_point_episodes_read_back_from_mcap(via_point_run):
    run_dir, out, env = via_point_run
    episodes = read_mcap(run_dir).episodes
    assert [e.episode for e in episodes] == list(range(N))
    for k, ep in enumerate(episodes):
        for key in ("pos", "vel", "pos_des", "reward", "mass_pos", "via_points", "context", "via_error"):
            assert torch.equal(ep.data[key], out[key][k]), key
        assert ep.scene.render == check_render_spec(env.render_spec)
    # what the spec names: the mass's 3D path is its 2-D position, zero-padded
    assert torch.equal(out["mass_pos"][..., :2], out["pos"]) and not out["mass_pos"][..., 2].any()


def test_via_point_scene_in_rerun(via_point_run):
    run_dir, out, _ = via_point_run
    rec = read_rrd(run_dir)
    for k in range(N):
        ep = rollout_path(0, k)
        assert {f"{ep}/scene/mass_path", f"{ep}/scene/mass", f"{ep}/scene/via"} <= rec.entity_paths
        _, strips = rec.column(f"{ep}/scene/mass_path", "LineStrips3D:strips")
        assert np.array_equal(np.array(strips[0][0]), out["mass_pos"][k].numpy())
        _, via = rec.column(f"{ep}/scene/via", "Points3D:positions")
        assert np.array_equal(np.array(via[0]).reshape(-1, 3), out["via_points"][k].numpy())


def test_more_dofs_than_3d_draw_only_the_joint_plots():
    env = ViaPointEnv(batch_size=[2], num_dof=5)
    env.reset()
    out = env.run_episodes(torch.zeros(2, T, 5), torch.zeros(2, T, 5))
    assert env.render_spec == {} and "mass_pos" not in out.keys()


@pytest.mark.parametrize("spec,match", [
    ({"meshes": {}}, r"sections \['meshes'\]"),
    ({"paths": {"tip": 3}}, r"render_spec\['paths'\]\['tip'\] must be a key name"),
    ({"frames": {"box": {"orientation": "q"}}}, r"render_spec\['frames'\]\['box'\] must be a dict with a 'position'"),
    ({"targets": {"goal": {"position": "g", "marker": [1, 2]}}}, r"'marker'\] must be 3 half sizes"),
    ({"frames": {"box": {"position": "p", "colour": "red"}}}, r"has \['colour'\]"),
])
def test_bad_render_spec_is_named(spec, match):
    with pytest.raises(ValueError, match=match):
        Scene.build([], [], spec)


@pytest.mark.parametrize("bodies, spec, match", [
    (["world", "foot"], {"paths": {"foot": "foot_pos"}}, r"render_spec\['paths'\]\['foot'\] has the name of a body"),
    ([], {"frames": {"box": {"position": "p"}}, "points": {"box": "b"}},
     r"render_spec\['points'\]\['box'\] has the name of a render_spec frames entry"),
    ([], {"paths": {"tip": "t"}, "points": {"tip": "v"}}, r"render_spec\['points'\]\['tip'\] has the name of a render_spec paths"),
])
def test_a_path_or_points_named_as_a_body_or_frame_is_refused(bodies, spec, match):
    """A path's moving point is in world coordinates; under a body's entity rerun would draw it in that
    body's frame (with its bodies drawn, the hopper's foot-site point would stand at scene/foot, the foot
    body's frame)."""
    with pytest.raises(ValueError, match=match):
        Scene.build(bodies, [], spec)
    Scene.build(bodies, [], {k: {f"{n}_{k}": e for n, e in v.items()} for k, v in spec.items()})  # renamed: accepted


def test_logging_code_names_no_task_key():
    """No module of erl.logging names box pushing's keys."""
    for path in sorted((ROOT / "erl" / "logging").glob("*.py")):
        text = path.read_text()
        for key in ("box_pos", "box_quat", "goal_pos", "goal_quat", "rod_tip"):
            assert key not in text, f"{path.name} names {key!r}"
