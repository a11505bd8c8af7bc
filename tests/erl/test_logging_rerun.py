"""RerunLogger: the .rrd holds the documented entities, timelines and series (read back with rerun.chunk)."""

import numpy as np
import pytest
import rerun as rr
import torch
from rerun.chunk import RrdReader
from torchrl.record.loggers import Logger

from erl.logging import LogFileError, LogTruncatedWarning, RerunLogger, read_rrd
from episode_fixtures import SYNTHETIC_RENDER, synthetic_episodes
from erl.logging.rerun_logger import rollout_path

N, T, D, B = 2, 100, 7, 10
DT = 0.02


@pytest.fixture(scope="module")
def logged_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("rerun_run")
    episodes, body_names, geoms = synthetic_episodes(N, T, D, B, seed=3)
    g = torch.Generator().manual_seed(4)
    pos_std = 0.1 * torch.rand(N, T, D, generator=g)
    vel_std = 0.2 * torch.rand(N, T, D, generator=g)
    logger = RerunLogger(run_dir, log_every=2, num_episodes=N, dt=DT)
    for it in range(3):  # episodes at 0 and 2
        logger.log_episodes(it, episodes, geoms=geoms, body_names=body_names, render=SYNTHETIC_RENDER, pos_std=pos_std, vel_std=vel_std)
        logger.log_scalar("train/success_rate", 0.1 * it, step=it)
        logger.log_metrics({"loss/policy": torch.tensor(2.0 - it), "diag/kl_mean": 0.01 * it}, step=it)
    logger.log_hparams({"lr": 3e-4, "mp": {"num_basis": 9}})
    logger.log_histogram("diag/entropy", torch.randn(50), step=2)
    logger.log_video("media/rollout", torch.rand(3, 3, 8, 8), step=2)
    logger.close()
    return logger, read_rrd(run_dir), episodes, body_names, geoms, pos_std, vel_std


def test_uses_its_own_recording_and_torchrl_interface(logged_run):
    logger = logged_run[0]
    assert isinstance(logger, Logger)
    assert isinstance(logger.recording, rr.RecordingStream)
    assert rr.get_global_data_recording() is None
    assert logger.path.name == "rollouts.rrd"
    assert RrdReader(str(logger.path)).blueprints(), "the default blueprint is stored in the file"


def test_entities_of_the_layout(logged_run):
    _, rec, _, body_names, geoms, _, _ = logged_run
    paths = rec.entity_paths
    for it in (0, 2):
        for k in range(N):
            ep = rollout_path(it, k)
            expected = {ep, f"{ep}/reward", f"{ep}/scene/goal", f"{ep}/scene/goal/marker", f"{ep}/scene/rod_tip_path",
                        f"{ep}/scene/rod_tip"}
            expected |= {f"{ep}/scene/{b}" for b in body_names}
            expected |= {f"{ep}/joints/{kind}/q{d}/{s}" for kind in ("pos", "vel") for d in range(D)
                         for s in ("actual", "mp")}
            assert expected <= paths, expected - paths
        assert f"{rollout_path(it)}/summary" in paths
    assert not any(p.startswith("/rollouts/iter_000001") for p in paths), "log_every=2 skips iteration 1"
    assert {"/curves/train/success_rate", "/curves/loss/policy", "/curves/diag/kl_mean",
            "/curves/logged_episodes/ep_0/return", "/hparams", "/histograms/diag/entropy",
            "/media/media/rollout"} <= paths
    # geometry: static shapes in the body frames
    ep = rollout_path(0, 0)
    assert "Capsules3D:radii" in rec.components(f"{ep}/scene/link0/link0_geom")
    assert "Cylinders3D:lengths" in rec.components(f"{ep}/scene/rod/rod_geom")
    assert "Boxes3D:half_sizes" in rec.components(f"{ep}/scene/box/box_geom")
    assert "Ellipsoids3D:half_sizes" in rec.components(f"{ep}/scene/rod/tip")
    assert rec.is_static(f"{ep}/scene/box/box_geom", "Boxes3D:half_sizes")
    _, half = rec.column(f"{ep}/scene/box/box_geom", "Boxes3D:half_sizes")
    assert np.allclose(half[0][0], geoms[-3]["size"])


def test_joint_series_and_mp_band(logged_run):
    _, rec, episodes, _, _, pos_std, vel_std = logged_run
    for kind, act, des, std in (("pos", "pos", "pos_des", pos_std), ("vel", "vel", "vel_des", vel_std)):
        for k, d in ((0, 0), (1, 6)):
            base = f"{rollout_path(2, k)}/joints/{kind}/q{d}"
            assert rec.timelines(f"{base}/actual") == {"iteration", "sim_time"}
            t, v = rec.scalars(f"{base}/actual", "sim_time")
            assert np.allclose(t, DT * np.arange(T + 1), atol=1e-9)
            assert np.array_equal(v[:, 0], episodes[act][k, :, d].double().numpy())  # float32 values, exact
            t, v = rec.scalars(f"{base}/mp", "sim_time")
            assert np.allclose(t, DT * np.arange(1, T + 1), atol=1e-9)
            desired = episodes[des][k, :, d].double().numpy()
            band = 2 * std[k, :, d].double().numpy()
            assert np.array_equal(v[:, 0], desired)
            assert np.allclose(v[:, 1], desired + band) and np.allclose(v[:, 2], desired - band)
            assert rec.is_static(f"{base}/mp", "SeriesLines:names")
            _, names = rec.column(f"{base}/mp", "SeriesLines:names")
            assert names[0] == [f"q{d} desired", f"q{d} MP +2σ", f"q{d} MP −2σ"]
            it, _ = rec.scalars(f"{base}/actual", "iteration")
            assert set(it.tolist()) == {2}
    t, v = rec.scalars(f"{rollout_path(0, 1)}/reward", "sim_time")
    assert np.array_equal(v[:, 0], episodes["reward"][1].double().numpy())


def test_body_poses_and_rod_tip(logged_run):
    _, rec, episodes, body_names, _, _, _ = logged_run
    b = body_names.index("rod")
    path = f"{rollout_path(0, 1)}/scene/rod"
    t, trans = rec.column(path, "Transform3D:translation", "sim_time")
    assert np.allclose(t, DT * np.arange(T + 1))
    assert np.array_equal(np.array([x[0] if isinstance(x[0], list) else x for x in trans]).reshape(T + 1, 3),
                          episodes["body_pos"][1, :, b].numpy())
    _, quat = rec.column(path, "Transform3D:quaternion", "sim_time")
    q = np.array(quat).reshape(T + 1, 4)  # rerun: x, y, z, w; the task: w, x, y, z
    wxyz = episodes["body_quat"][1, :, b].numpy()
    assert np.array_equal(q, np.concatenate([wxyz[:, 1:], wxyz[:, :1]], axis=1))
    _, strips = rec.column(f"{rollout_path(0, 1)}/scene/rod_tip_path", "LineStrips3D:strips")  # static
    assert np.array_equal(np.array(strips[0][0]), episodes["rod_tip_pos"][1].numpy())
    t, tip = rec.column(f"{rollout_path(0, 1)}/scene/rod_tip", "Points3D:positions", "sim_time")
    assert np.allclose(t, DT * np.arange(T + 1))
    assert np.array_equal(np.array(tip).reshape(T + 1, 3), episodes["rod_tip_pos"][1].numpy())


def test_training_curves_on_the_iteration_timeline(logged_run):
    rec = logged_run[1]
    steps, values = rec.scalars("/curves/train/success_rate", "iteration")
    assert steps.tolist() == [0, 1, 2] and np.allclose(values[:, 0], [0.0, 0.1, 0.2])
    steps, values = rec.scalars("/curves/loss/policy", "iteration")
    assert values[:, 0].tolist() == [2.0, 1.0, 0.0]
    steps, values = rec.scalars("/curves/logged_episodes/ep_0/return", "iteration")
    assert steps.tolist() == [0, 2]


def test_bad_recording_files(tmp_path):
    for content, message in ((None, "no such file"), (b"", "empty"), (b"garbage" * 20, "not an RRD file")):
        path = tmp_path / "x.rrd"
        if content is not None:
            path.write_bytes(content)
        with pytest.raises(LogFileError, match=message):
            read_rrd(path)
    good = tmp_path / "good"
    with RerunLogger(good, dt=DT) as logger:
        logger.log_scalar("train/return", 1.0, step=0)
    data = logger.path.read_bytes()
    cut = tmp_path / "cut.rrd"
    cut.write_bytes(data[: len(data) // 2])  # inside the footer written at close: the chunks before it are kept
    with pytest.warns(LogTruncatedWarning, match="truncated"):
        assert read_rrd(cut).chunks
    cut.write_bytes(data[:20])  # inside the first message
    with pytest.raises(LogFileError, match="truncated or corrupted"):
        read_rrd(cut)


def test_bad_path_fails_at_construction(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(LogFileError, match="cannot create the run directory"):
        RerunLogger(blocker / "run")


def test_default_blueprint_has_the_four_panels(logged_run):
    logger = logged_run[0]
    reader = RrdReader(str(logger.path))
    names, origins, timelines = set(), set(), set()
    for store in reader.blueprints():
        for chunk in reader.stream(store=store).to_chunks():
            rb = chunk.to_record_batch()
            for col, out in (("display_name", names), ("space_origin", origins), ("timeline", timelines)):
                for n in rb.schema.names:
                    if n.endswith(col):
                        out.update(v[0] for v in rb.column(rb.schema.names.index(n)).to_pylist() if v)
    assert "rollout 3D (iteration 2)" in names and "training curves" in names
    assert any(n.startswith("joint positions") for n in names) and any(n.startswith("joint velocities") for n in names)
    assert {rollout_path(2), "/curves", f"{rollout_path(2, 1)}/joints/vel/q6"} <= origins
    assert "sim_time" in timelines


def test_write_failures_warn_and_never_raise(tmp_path, logged_run):
    from erl.logging import LoggingFailedWarning

    episodes, body_names, geoms = logged_run[2], logged_run[3], logged_run[4]
    logger = RerunLogger(tmp_path, log_every=1, num_episodes=1, dt=DT)
    real = logger.experiment

    class Broken:
        def __getattr__(self, name):
            def fail(*args, **kwargs):
                raise RuntimeError("sink is gone")
            return fail

    logger.experiment = Broken()
    with pytest.warns(LoggingFailedWarning, match="sink is gone"):
        assert logger.log_episodes(0, episodes, geoms=geoms, body_names=body_names, render=SYNTHETIC_RENDER) is False
    with pytest.warns(LoggingFailedWarning):
        assert logger.log_scalar("train/return", 1.0, step=0) is False
    with pytest.warns(LoggingFailedWarning, match="flush failed"):
        logger.flush()
    with pytest.warns(LoggingFailedWarning, match="closing"):
        logger.close()
    real.disconnect()


def test_a_physics_change_is_in_the_episode_table_and_curves(tmp_path):
    """Episodes of tasks.box_pushing.change carry when the box's physics changed and by how much."""
    episodes, body_names, geoms = synthetic_episodes(N, T, D, B, seed=3)
    episodes["change_time"] = torch.tensor([0.4, 1.2])
    episodes["change_factor"] = torch.tensor([0.25, 0.5])
    logger = RerunLogger(tmp_path, log_every=1, num_episodes=N, dt=DT)
    logger.log_episodes(0, episodes, geoms=geoms, body_names=body_names, render=SYNTHETIC_RENDER)
    logger.close()
    rec = read_rrd(tmp_path)
    _, (doc,) = rec.column(f"{rollout_path(0)}/summary", "TextDocument:text")
    text = doc[0] if isinstance(doc, list) else doc
    header, rule, first, second = [line for line in text.splitlines() if line.startswith("|")]
    assert "change time" in header and "change factor" in header
    assert "0.4" in first and "0.25" in first and "1.2" in second and "0.5" in second
    t, v = rec.scalars("/curves/logged_episodes/ep_1/change_time", "iteration")
    assert list(v) == [pytest.approx(1.2)]
    for k, step in ((0, 20), (1, 60)):  # a mark on every velocity panel at the state of the change
        times, values = rec.column(f"{rollout_path(0, k)}/joints/vel/q3/change", "Scalars:scalars", timeline="sim_time")
        np.testing.assert_allclose(times, [step * DT], rtol=1e-9)
        np.testing.assert_allclose(np.ravel(values[0]), episodes["vel"][k, step, 3].numpy(), rtol=1e-6)
    assert f"{rollout_path(0, 0)}/joints/pos/q3/change" not in rec.entity_paths
