"""What the loggers draw of a Meta-World episode: the geoms MuJoCo's own viewer draws (its
``mjv_updateScene``), placed by the logged body poses where MuJoCo puts them, meshes coarsened by
vertex clustering (checked against a plain grouping), through rerun and MCAP and back."""

import numpy as np
import pytest
import torch

pytest.importorskip("metaworld", reason="scripts/install.sh installs metaworld 3.1.1")

import mujoco  # noqa: E402

from erl.logging import McapLogger, RerunLogger, read_mcap, read_rrd  # noqa: E402
from erl.logging.episode import Scene  # noqa: E402
from erl.logging.rerun_logger import rollout_path  # noqa: E402
from tasks.geoms import cluster_vertices, render_geoms, visible_in_viewer  # noqa: E402
from tasks.metaworld import MetaWorldEnv  # noqa: E402

torch.set_num_threads(1)
N = 2


@pytest.fixture(scope="module", params=["door-open-v3"])
def episode(request):
    """Two short episodes of a random walk of the hand (door open: the most drawn geoms of the five suite
    tasks, meshes of the arm, the door and its lock)."""
    env = MetaWorldEnv(request.param, batch_size=[N], duration=0.5, seed=3)
    start = env.reset()["init_pos"]
    g = torch.Generator().manual_seed(0)
    pos = start[:, None] + 0.1 * torch.randn(N, env.num_steps, 4, generator=g).cumsum(1) / env.num_steps ** 0.5
    return env, env.run_episodes(pos, torch.zeros_like(pos))


def _mat(quat) -> np.ndarray:
    out = np.zeros(9)
    mujoco.mju_quat2Mat(out, np.asarray(quat, dtype=np.float64))
    return out.reshape(3, 3)


def _viewer_geoms(model, data) -> list:
    """(geom id, type, world position, rotation, rgba) of every geom MuJoCo's visualiser draws with its
    default options, planes aside (the loggers draw no planes)."""
    scene, camera = mujoco.MjvScene(model, maxgeom=2000), mujoco.MjvCamera()
    mujoco.mjv_updateScene(model, data, mujoco.MjvOption(), None, camera, mujoco.mjtCatBit.mjCAT_ALL, scene)
    out = []
    for i in range(scene.ngeom):
        v = scene.geoms[i]
        if v.objtype == mujoco.mjtObj.mjOBJ_GEOM and v.type != mujoco.mjtGeom.mjGEOM_PLANE:
            out.append((v.objid, int(v.type), np.array(v.pos, dtype=np.float64),
                        np.array(v.mat, dtype=np.float64).reshape(3, 3), np.array(v.rgba, dtype=np.float64)))
    return out


def test_drawn_geoms_are_what_mujocos_viewer_draws_where_it_draws_them(episode):
    """Each geom of render_geoms(), placed by the logged pose of its body at the last state, is one of the
    viewer's geoms at its position, orientation and colour, and every viewer geom is drawn once."""
    env, out = episode
    geoms = env.render_geoms()
    kinds = {"box": mujoco.mjtGeom.mjGEOM_BOX, "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE,
             "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER, "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
             "ellipsoid": mujoco.mjtGeom.mjGEOM_ELLIPSOID, "mesh": mujoco.mjtGeom.mjGEOM_MESH}
    for i in range(N):
        viewer = _viewer_geoms(env.envs[i].model, env.envs[i].data)
        assert len(geoms) == len(viewer)
        unmatched = list(viewer)
        for geom in geoms:
            b = env.body_names.index(geom["body"])
            body_rot = _mat(out["body_quat"][i, -1, b].double().numpy())
            pos = out["body_pos"][i, -1, b].double().numpy() + body_rot @ np.array(geom["pos"])
            rot = body_rot @ _mat(geom["quat"])
            hits = [v for v in unmatched if v[1] == kinds[geom["type"]] and np.abs(v[2] - pos).max() < 1e-5
                    and np.abs(v[3] - rot).max() < 1e-5]
            assert len(hits) >= 1, (geom["body"], geom["type"], pos)
            np.testing.assert_allclose(hits[0][4], geom["rgba"], atol=1e-6)
            unmatched.remove(hits[0])
        assert not unmatched


def test_body_poses_hold_on_the_states_mujoco_left(episode):
    """``body_pos`` / ``body_quat`` of the last state are MuJoCo's ``xpos`` / ``xquat`` of the env now;
    the first state's are the reset's; and they differ (the arm moved)."""
    env, out = episode
    ids = [env.envs[0].model.body(n).id if not n.startswith("body_") else int(n[5:]) for n in env.body_names]
    for i in range(N):
        np.testing.assert_allclose(out["body_pos"][i, -1].numpy(), env.envs[i].data.xpos[ids], atol=1e-6)
        np.testing.assert_allclose(out["body_quat"][i, -1].numpy(), env.envs[i].data.xquat[ids], atol=1e-6)
    hand = env.body_names.index("hand")
    assert (out["body_pos"][:, -1, hand] - out["body_pos"][:, 0, hand]).norm(dim=-1).min() > 1e-3
    spec = env.episode_spec()
    for key in ("body_pos", "body_quat"):
        assert tuple(out[key].shape[1:]) == spec[key][0] and out[key].dtype == spec[key][1]
    now = env.render_state()
    assert torch.equal(now["body_pos"], out["body_pos"][:, -1]) and torch.equal(now["body_quat"], out["body_quat"][:, -1])


def test_meshes_are_the_models_meshes_coarsened(episode):
    """Full meshes (mesh_cell=0) span MuJoCo's bounding box of each mesh geom (``geom_aabb``, in the
    geom's frame); the drawn ones, on 2 cm cells, have fewer vertices and lie inside the full ones' box."""
    env, _ = episode
    model = env.envs[0].model
    visible = visible_in_viewer(model)
    full = [g for g in render_geoms(model, visible, mesh_cell=0.0) if g["type"] == "mesh"]
    coarse = [g for g in env.render_geoms() if g["type"] == "mesh"]
    ids = [g for g in range(model.ngeom) if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH and visible(g)]
    assert len(full) == len(coarse) == len(ids) > 0
    for g, f, c in zip(ids, full, coarse):
        centre, half = model.geom_aabb[g, :3], model.geom_aabb[g, 3:]
        v = np.array(f["vertices"])
        np.testing.assert_allclose(v.min(0), centre - half, atol=1e-6)
        np.testing.assert_allclose(v.max(0), centre + half, atol=1e-6)
        w = np.array(c["vertices"])
        assert len(w) < len(v) and (w >= v.min(0) - 1e-12).all() and (w <= v.max(0) + 1e-12).all()
    assert sum(len(c["faces"]) for c in coarse) < 0.2 * sum(len(f["faces"]) for f in full)


def test_cluster_vertices_is_a_grouping_by_cell():
    """Against a plain dict grouping: the merged vertices are the cells' means; the triangles are the
    input's whose corners fall into three cells, each kept once; every vertex returned is used."""
    rng = np.random.default_rng(0)
    vertices = rng.uniform(0, 1, (300, 3))
    faces = np.array([rng.choice(300, 3, replace=False) for _ in range(500)])
    faces = np.concatenate([faces, faces[:20]])  # repeated triangles are kept once
    cell = 0.2
    cells: dict = {}
    for i, v in enumerate(vertices):
        cells.setdefault(tuple(np.floor(v / cell).astype(int)), []).append(i)
    mean = {key: vertices[idx].mean(0) for key, idx in cells.items()}
    of = {i: key for key, idx in cells.items() for i in idx}
    expected = set()
    for f in faces:
        keys = [of[i] for i in f]
        if len(set(keys)) == 3:
            expected.add(frozenset(keys))
    got_v, got_f = cluster_vertices(vertices, faces, cell)
    key_of = {tuple(np.round(m, 12)): key for key, m in mean.items()}
    got = [frozenset(key_of[tuple(np.round(got_v[i], 12))] for i in f) for f in got_f]
    assert len(got) == len(set(got)) and set(got) == expected
    assert set(got_f.ravel()) == set(range(len(got_v)))
    with pytest.raises(ValueError, match="cell must be a positive length"):
        cluster_vertices(vertices, faces, 0.0)
    with pytest.raises(ValueError, match="mesh_cell must be None or a length"):
        render_geoms(mujoco.MjModel.from_xml_string("<mujoco/>"), mesh_cell=-1.0)


def test_meta_world_episodes_draw_their_bodies_in_rerun_and_mcap(episode, tmp_path):
    env, out = episode
    geoms = env.render_geoms()
    for logger in (RerunLogger(tmp_path, log_every=1, num_episodes=1, dt=env.dt),
                   McapLogger(tmp_path, log_every=1, num_episodes=1, dt=env.dt)):
        assert logger.log_episodes(0, out, geoms=geoms, body_names=env.body_names, render=env.render_spec)
        logger.close()
    (logged,) = read_mcap(tmp_path).episodes
    assert torch.equal(logged.data["body_pos"], out["body_pos"][0])
    assert logged.scene == Scene.build(env.body_names, geoms, env.render_spec)
    meshes = [g for g in logged.scene.geoms if g["type"] == "mesh"]
    assert meshes and all(len(g["faces"]) > 0 for g in meshes)
    rec = read_rrd(tmp_path)
    root = f"{rollout_path(0, 0)}/scene"
    drawn = Scene.build(env.body_names, geoms, env.render_spec).geoms
    l0 = next(g for g in drawn if g["body"] == "right_l0" and g["type"] == "mesh")
    _, positions = rec.column(f"{root}/right_l0/{l0['name']}", "Mesh3D:vertex_positions")
    np.testing.assert_allclose(np.array(positions[0]).reshape(-1, 3), l0["vertices"], atol=1e-6)
    _, indices = rec.column(f"{root}/right_l0/{l0['name']}", "Mesh3D:triangle_indices")
    assert np.array_equal(np.array(indices[0]).reshape(-1, 3), l0["faces"])
    # the paths of render_spec sit beside the bodies, named apart from them
    assert {f"{root}/tcp_path", f"{root}/main_object_path", f"{root}/goal", f"{root}/hand"} <= rec.entity_paths


@pytest.mark.parametrize("change, match", [
    ({"faces": [[0, 1, 7]]}, r"faces must be integer indices in \[0, 3\)"),
    ({"faces": [[0, 1]]}, r"faces must have shape \[F, 3\]"),
    ({"vertices": [[0, 0, 0], [1, 0, 0]]}, r"vertices must have shape \[V, 3\] with V >= 3"),
    ({"vertices": [[0, 0, 0], [1, 0, float("nan")], [0, 1, 0]]}, "vertices must be finite"),
    ({"faces": [[0, 1, 2.5]]}, "faces must be integer indices"),
])
def test_a_bad_mesh_is_named(change, match):
    mesh = {"name": "link", "body": "world", "type": "mesh", "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0]],
            "faces": [[0, 1, 2]], **change}
    with pytest.raises(ValueError, match=r"geoms\[0\] \('link', a mesh\): " + match):
        Scene.build(["world"], [mesh])
