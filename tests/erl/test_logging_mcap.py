"""McapLogger and the MCAP reader: exact round trip, truncated files, bad files, failing disks, Foxglove layout."""

import json
import shutil
import warnings

import mcap.reader
import pytest
import torch
from mcap.writer import Writer
from torchrl.record.loggers import Logger

from erl.logging import (
    LogFileError,
    LoggingFailedWarning,
    LogTruncatedWarning,
    McapLogger,
    read_mcap,
)
from episode_fixtures import SYNTHETIC_RENDER, synthetic_episodes

N, T, D, B = 2, 100, 7, 10
DT = 0.02


@pytest.fixture
def scene_episodes():
    episodes, body_names, geoms = synthetic_episodes(N, T, D, B, seed=1)
    g = torch.Generator().manual_seed(2)
    pos_std = 0.1 * torch.rand(N, T, D, generator=g)
    vel_std = 0.3 * torch.rand(N, T, D, generator=g)
    return episodes, body_names, geoms, pos_std, vel_std


def _log_run(run_dir, scene_episodes, iterations=(0, 1, 2), **kw):
    episodes, body_names, geoms, pos_std, vel_std = scene_episodes
    logged = {}
    logger = McapLogger(run_dir, log_every=1, num_episodes=N, dt=DT, **kw)
    for it in iterations:
        td = episodes.clone()
        td["pos"] = td["pos"] + it  # distinct per iteration
        assert logger.log_episodes(it, td, geoms=geoms, body_names=body_names, render=SYNTHETIC_RENDER, pos_std=pos_std, vel_std=vel_std)
        logger.log_scalar("train/success_rate", 0.25 * it, step=it)
        logger.log_scalar("loss/policy", torch.tensor(1.0 / (it + 1)), step=it)
        expected = td.clone()
        expected["pos_std"], expected["vel_std"] = pos_std, vel_std
        logged[it] = expected
    return logger, logged


def _assert_equal_td(expected, actual):
    keys = set(expected.keys(True, True))
    assert keys == set(actual.keys(True, True))
    for key in keys:
        a, b = expected[key], actual[key]
        assert a.dtype == b.dtype and a.shape == b.shape, key
        assert torch.equal(a, b) or (a.is_floating_point() and torch.allclose(a, b, equal_nan=True, rtol=0, atol=0)), key


def test_round_trip_is_exact(tmp_path, scene_episodes):
    logger, logged = _log_run(tmp_path, scene_episodes)
    logger.log_hparams({"lr": 3e-4, "mp": {"num_basis": 9}})
    logger.close()

    run = read_mcap(tmp_path)
    assert not run.truncated and run.problems == []
    assert [(e.iteration, e.episode, e.batch_index) for e in run.episodes] == [
        (it, k, k) for it in (0, 1, 2) for k in range(N)
    ]
    for it in run.iterations():
        assert it.data.batch_size == torch.Size([N])
        assert it.dt == DT
        _assert_equal_td(logged[it.iteration], it.data)  # float32 exact, bool and shapes kept
    ep = run.episodes[0]
    assert ep.data["pos"].shape == (T + 1, D) and ep.data["pos_des"].shape == (T, D)
    assert ep.data["body_pos"].shape == (T + 1, B, 3) and ep.data["success"].shape == ()
    assert ep.scene.body_names == scene_episodes[1] and len(ep.scene.geoms) == len(scene_episodes[2])
    steps, values = run.scalars["train/success_rate"]
    assert steps.tolist() == [0, 1, 2] and values.tolist() == [0.0, 0.25, 0.5]
    assert run.scalars["loss/policy"][1].tolist() == pytest.approx([1.0, 0.5, 1 / 3])
    assert run.hparams == {"lr": 3e-4, "mp": {"num_basis": 9}}


def test_non_finite_values_round_trip(tmp_path, scene_episodes):
    episodes, body_names, geoms, _, _ = scene_episodes
    td = episodes.clone()
    td["pos"][0, 5, 1] = float("nan")
    td["vel"][1, 7, 2] = float("inf")
    td["body_pos"][0, 3, 2, 0] = -float("inf")
    td["episode_return"][1] = float("nan")
    with McapLogger(tmp_path, log_every=1, num_episodes=N, dt=DT) as logger:
        logger.log_episodes(0, td, geoms=geoms, body_names=body_names, render=SYNTHETIC_RENDER)
    # every message is standard JSON (no NaN/Infinity tokens), as Foxglove requires
    with open(logger.path, "rb") as f:
        for _, _, message in mcap.reader.make_reader(f).iter_messages():
            json.loads(message.data, parse_constant=lambda c: pytest.fail(f"non-standard JSON constant {c}"))
    _assert_equal_td(td, read_mcap(logger.path).iterations()[0].data)


def test_log_every_and_episode_selection(tmp_path, scene_episodes):
    episodes, body_names, geoms, _, _ = scene_episodes
    logger = McapLogger(tmp_path, log_every=5, num_episodes=4, dt=DT)  # more than N: clipped to N
    written = [logger.log_episodes(it, episodes, geoms=geoms, body_names=body_names, render=SYNTHETIC_RENDER) for it in range(11)]
    assert written == [it % 5 == 0 for it in range(11)]
    assert logger.log_episodes(3, episodes, episode_indices=[1], force=True)
    logger.close()
    run = read_mcap(logger.path)
    assert run.iteration_indices == [0, 3, 5, 10]
    assert [len(it.episodes) for it in run.iterations()] == [N, 1, N, N]
    (ep,) = run.select(iteration=3)
    assert ep.batch_index == 1 and torch.equal(ep.data["pos"], episodes["pos"][1])
    assert run.select(iteration=-1, episode=1)[0].iteration == 10


def test_killed_run_keeps_complete_episodes(tmp_path, scene_episodes):
    logger, logged = _log_run(tmp_path / "run", scene_episodes, chunk_size=8 * 1024)
    # killed: never closed, so there is no footer; every log_episodes completed its chunks
    data = logger.path.read_bytes()
    killed = tmp_path / "killed.mcap"
    killed.write_bytes(data)
    with pytest.warns(LogTruncatedWarning, match="truncated"):
        run = read_mcap(killed)
    assert run.truncated and run.iteration_indices == [0, 1, 2]
    # cut inside the last iteration's chunks: the complete earlier episodes come back exactly
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.8)])
    with pytest.warns(LogTruncatedWarning):
        run = read_mcap(cut)
    assert 2 <= len(run.episodes) < 3 * N
    for ep in run.episodes:
        expected = logged[ep.iteration][ep.episode]
        _assert_equal_td(expected, ep.data)
    logger.close()


@pytest.mark.parametrize(
    "content, message",
    [
        (None, "no such file"),
        (b"", "empty"),
        (b"this is not an mcap file at all", "not an MCAP file"),
        (b"\x89MCA", "truncated inside the MCAP header"),
        (b"\x89MCAP0\r\n" + b"\x00" * 5, "truncated or corrupted before its first complete chunk"),
    ],
)
def test_bad_files_raise_log_file_error(tmp_path, content, message):
    path = tmp_path / "bad.mcap"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(LogFileError, match=message) as info:
        read_mcap(path)
    assert str(path) in str(info.value)
    assert isinstance(info.value, ValueError)


def test_foreign_mcap_and_empty_run_dir(tmp_path):
    with pytest.raises(LogFileError, match="no \\*.mcap file"):
        read_mcap(tmp_path)
    path = tmp_path / "other.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        cid = w.register_channel("/something/else", "json", sid)
        w.add_message(cid, log_time=1, data=b"{}", publish_time=1)
        w.finish()
    with pytest.raises(LogFileError, match="without erl channels"):
        read_mcap(path)


def test_disk_failure_warns_keeps_training_and_data(tmp_path, scene_episodes):
    episodes, body_names, geoms, _, _ = scene_episodes
    logger = McapLogger(tmp_path, log_every=1, num_episodes=N, dt=DT)
    assert logger.log_episodes(0, episodes, geoms=geoms, body_names=body_names, render=SYNTHETIC_RENDER)

    def full(_data):
        raise OSError(28, "No space left on device")

    logger.experiment.file.write = full
    with pytest.warns(LoggingFailedWarning, match="No space left"):
        assert logger.log_episodes(1, episodes) is False
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warned once; later calls are silent no-ops
        assert logger.log_scalar("train/success_rate", 1.0, step=1) is False
        assert logger.log_episodes(2, episodes) is False
        logger.flush()
    logger.close()  # must not raise either
    assert logger.failed
    run = read_mcap(logger.path)  # sealed with a footer after the last complete record
    assert run.iteration_indices == [0]
    _assert_equal_td(episodes, run.iterations()[0].data)


def test_bad_input_and_bad_run_dir_raise(tmp_path, scene_episodes):
    episodes = scene_episodes[0]
    logger = McapLogger(tmp_path, log_every=1, num_episodes=N, dt=DT)
    with pytest.raises(ValueError, match="lack the keys"):
        logger.log_episodes(0, episodes.exclude("pos_des"))
    with pytest.raises(ValueError, match="pos_std"):
        logger.log_episodes(0, episodes, pos_std=torch.zeros(N, T, D + 1))
    with pytest.raises(ValueError, match="geoms"):
        logger.log_episodes(0, episodes, geoms=[{"name": "g", "type": "mesh"}])
    logger.close()
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(LogFileError, match="cannot create the run directory"):
        McapLogger(blocker / "run")
    # an existing file is never overwritten
    assert McapLogger(tmp_path).path.name == "rollouts-1.mcap"


def test_torchrl_logger_interface_and_foxglove_layout(tmp_path, scene_episodes):
    episodes, body_names, geoms, pos_std, vel_std = scene_episodes
    logger = McapLogger(tmp_path, log_every=1, num_episodes=1, dt=DT)
    assert isinstance(logger, Logger)
    logger.log_metrics({"train/return": torch.tensor(3.0), "diag/kl_mean": 0.01}, step=4)
    logger.log_histogram("diag/entropy", torch.randn(100), step=4)
    logger.log_episodes(4, episodes, geoms=geoms, body_names=body_names, render=SYNTHETIC_RENDER, pos_std=pos_std, vel_std=vel_std)
    logger.close()

    with open(logger.path, "rb") as f:
        reader = mcap.reader.make_reader(f)
        summary = reader.get_summary()
        assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
        assert len(summary.chunk_indexes) > 1  # small chunks
        schemas = {s.id: s for s in summary.schemas.values()}
        channels = {c.topic: c for c in summary.channels.values()}
        assert all(c.message_encoding == "json" for c in channels.values())
        assert all(s.encoding == "jsonschema" for s in schemas.values())
        tf_schema = schemas[channels["/tf"].schema_id]
        assert tf_schema.name == "foxglove.FrameTransforms"  # a step's transforms in one message
        assert set(json.loads(tf_schema.data)["properties"]["transforms"]["items"]["properties"]) == {
            "timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"}
        assert schemas[channels["/scene"].schema_id].name == "foxglove.SceneUpdate"
        messages = [(m.log_time, json.loads(m.data)) for _, _, m in reader.iter_messages(topics=["/tf"])]
        (scene,) = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/scene"])]
    entities = {e["frame_id"]: e for e in scene["entities"]}
    assert all(e["frame_locked"] for e in entities.values())
    assert len(entities["ep0/link0"]["cylinders"]) == 1 and len(entities["ep0/link0"]["spheres"]) == 2  # capsule
    assert entities["ep0/box"]["cubes"][0]["size"] == {"x": 0.1, "y": 0.1, "z": 0.02}  # 2 * MuJoCo half sizes
    assert "ep0" in entities  # the world-fixed table
    assert all(set(m) == {"transforms"} for _, m in messages)
    # one message per step (T + 1 of them) of the logged episode and one at its start, each transform at its time
    assert len(messages) == T + 2
    assert all(t["timestamp"]["sec"] * 10**9 + t["timestamp"]["nsec"] == time for time, m in messages
               for t in m["transforms"])
    tfs = [t for _, m in messages for t in m["transforms"]]
    assert set(tfs[0]) == {"timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"}
    assert set(tfs[0]["timestamp"]) == {"sec", "nsec"} and set(tfs[0]["rotation"]) == set("xyzw")
    link0 = [m for m in tfs if m["child_frame_id"] == "ep0/link0"]
    assert len(link0) == T + 1 and link0[0]["parent_frame_id"] == "ep0"
    q = episodes["body_quat"][0, 0, 0]
    assert torch.equal(torch.tensor([link0[0]["rotation"][c] for c in "wxyz"], dtype=torch.float64).float(), q)
    run = read_mcap(logger.path)
    assert run.scalars["train/return"][1].tolist() == [3.0]
    assert run.histograms[0]["name"] == "diag/entropy" and sum(run.histograms[0]["counts"]) == 100
    shutil.rmtree(tmp_path)


def test_float32_is_written_as_its_shortest_decimal_and_read_back_exactly():
    """json_floats writes a float32 as the shortest decimal that names it (``0.6``, not the
    double ``0.6000000238418579``; numpy's, between 1e-14 and 1e21), and any JSON reader's double,
    cast to float32, is the same bits: random bit patterns over the whole range, subnormals and
    the extremes."""
    import numpy as np

    from erl.logging.episode import dumps, from_json_floats, json_floats

    rng = np.random.default_rng(0)
    bits = rng.integers(0, 2**32, size=200_000, dtype=np.uint64).astype(np.uint32)
    special = np.array([0.0, -0.0, 0.6, 1.0, np.finfo(np.float32).max, np.finfo(np.float32).tiny,
                        np.finfo(np.float32).smallest_subnormal, -np.finfo(np.float32).smallest_subnormal,
                        np.nextafter(np.float32(1), np.float32(2))], dtype=np.float32)
    values = np.concatenate([bits.view(np.float32), special])
    values = values[np.isfinite(values)]
    text = dumps(json_floats(values)).decode()
    back = np.array(json.loads(text), dtype=np.float64).astype(np.float32)
    assert np.array_equal(back.view(np.uint32), values.view(np.uint32))  # -0.0 too
    assert json.loads(dumps(json_floats(np.float32([0.6, -1.5e-3])))) == [0.6, -0.0015]
    # between 1e-14 and 1e21 the decimals are the shortest, numpy's own (formatted value by value)
    typical = np.concatenate([  # and values of few digits, at every count of digits
        (rng.choice([-1.0, 1.0], 20_000) * 10.0 ** rng.uniform(-13.9, 20.9, 20_000)).astype(np.float32),
        (rng.integers(1, 10**6, 6_000) * 10.0 ** rng.integers(-13, 14, 6_000)).astype(np.float32),
        np.float32([0.5, 1.0, 0.1, 0.25, 100.0, 1e-5, 3e7, 123456.0, 1234567.0, 0.001, 9.999999, 2.0**-20])])
    assert [repr(x) for x in json_floats(typical)] == [repr(float(x)) for x in typical.astype(str)]
    assert len(dumps(json_floats(typical))) < 0.7 * len(dumps(typical.astype(np.float64).tolist()))
    half = np.array([0.1, 65504.0, 6e-8], dtype=np.float16)
    assert torch.equal(from_json_floats(json.loads(dumps(json_floats(half))), torch.float16, [3]), torch.from_numpy(half))
    # non-finite values keep their encoding
    assert dumps(json_floats(np.float32([np.nan, np.inf, -np.inf, 0.25]))) == b"[null,1e999,-1e999,0.25]"


def test_a_resting_body_has_its_tf_only_where_a_viewer_needs_it(tmp_path, scene_episodes):
    """A body's /tf is left out at the steps where it rests (the same pose before and after), and
    kept at its first and last step and around each move: a lookup of the transforms written, the
    latest at or before a step (exactly) or Foxglove's interpolation between the two around it (to
    rounding), gives the logged pose at every step; /erl/body_poses keeps all steps."""
    episodes, body_names, geoms, pos_std, vel_std = scene_episodes
    episodes = episodes.clone()
    bpos, bquat = episodes["body_pos"], episodes["body_quat"]
    bpos[:, :, 1], bquat[:, :, 1] = bpos[:, :1, 1], bquat[:, :1, 1]  # welded to the world
    bpos[:, :41, 2], bquat[:, :41, 2] = bpos[:, :1, 2], bquat[:, :1, 2]  # rests, then moves from step 41
    bpos[:, 60:71, 3], bquat[:, 60:71, 3] = bpos[:, 60:61, 3], bquat[:, 60:61, 3]  # stops at steps 60-70
    with McapLogger(tmp_path, log_every=1, num_episodes=N, dt=DT) as logger:
        logger.log_episodes(0, episodes, geoms=geoms, body_names=body_names, render=SYNTHETIC_RENDER)
    with open(logger.path, "rb") as f:
        reader = mcap.reader.make_reader(f)
        tfs = [t for _, _, m in reader.iter_messages(topics=["/tf"]) for t in json.loads(m.data)["transforms"]]
    start = min(t["timestamp"]["sec"] * 10**9 + t["timestamp"]["nsec"] for t in tfs)

    def steps(frame):
        out = {}
        for t in tfs:
            if t["child_frame_id"] == frame:
                ns = t["timestamp"]["sec"] * 10**9 + t["timestamp"]["nsec"] - start
                out[round(ns / (DT * 1e9))] = [t["translation"][c] for c in "xyz"] + [t["rotation"][c] for c in "wxyz"]
        return out

    expected_steps = {1: {0, T}, 2: {0, 40, *range(41, T + 1)}, 3: set(range(T + 1)) - set(range(61, 70))}
    for k in range(N):
        for b in range(B):
            written = steps(f"ep{k}/{body_names[b]}")
            assert set(written) == expected_steps.get(b, set(range(T + 1))), (k, b)
            truth = torch.cat([bpos[k, :, b], bquat[k, :, b]], -1)
            keys = sorted(written)
            for s in range(T + 1):
                before = max(x for x in keys if x <= s)
                after = min(x for x in keys if x >= s)
                w = 0.0 if after == before else (s - before) / (after - before)
                lo, hi = (torch.tensor(written[x], dtype=torch.float64) for x in (before, after))
                assert torch.equal(lo.float(), truth[s]), (k, b, s)  # exact: the pose written last
                torch.testing.assert_close((1 - w) * lo + w * hi, lo, rtol=1e-15, atol=1e-15)
    (it,) = read_mcap(tmp_path).iterations()
    _assert_equal_td(episodes, it.data)


def test_real_box_pushing_episodes_round_trip(tmp_path):
    box_pushing = pytest.importorskip("tasks.box_pushing")
    env = box_pushing.BoxPushingEnv(batch_size=[2])
    td = env.reset()
    pos_des = td["init_pos"][:, None, :].expand(-1, env.num_steps, -1).contiguous()
    out = env.run_episodes(pos_des, torch.zeros_like(pos_des))
    with McapLogger(tmp_path, log_every=1, num_episodes=2, dt=env.dt) as logger:
        assert logger.log_episodes(0, out, geoms=env.render_geoms(), body_names=env.body_names, render=env.render_spec)
    (it,) = read_mcap(tmp_path).iterations()
    _assert_equal_td(out, it.data)
    assert it.scene.body_names == list(env.body_names)


def test_run_dir_across_relaunches_skips_empty_files_and_dedupes(tmp_path, scene_episodes):
    """Launch 1 logs 0-2 and is killed; launch 2 (resumed at its checkpoint, 1) logs 1-3; launch 3
    has nothing left to do; launch 4 is killed right after opening its file (0 bytes)."""
    first, _ = _log_run(tmp_path, scene_episodes, iterations=(0, 1, 2))
    first.close()
    second, logged = _log_run(tmp_path, scene_episodes, iterations=(1, 2, 3))
    second.log_scalar("train/success_rate", 0.9, step=2)  # the re-logged value counts
    second.close()
    McapLogger(tmp_path, log_every=1, num_episodes=N, dt=DT).close()  # nothing logged
    (tmp_path / "rollouts-9.mcap").write_bytes(b"")  # killed before the header
    files = sorted(tmp_path.glob("*.mcap"))
    assert len(files) == 4
    with pytest.warns(LogTruncatedWarning, match="skipped 2 unreadable"):
        run = read_mcap(tmp_path)
    assert [(ep.iteration, ep.episode) for ep in run.episodes] == [(i, k) for i in range(4) for k in range(N)]
    for ep in run.episodes:
        if ep.iteration >= 1:  # the copy of the second launch
            _assert_equal_td(logged[ep.iteration][ep.batch_index], ep.data)
    its, values = run.scalars["train/success_rate"]
    assert its.tolist() == [0, 1, 2, 3] and values.tolist() == [0.0, 0.25, 0.9, 0.75]
    assert len(run.paths) == 2 and any("empty" in p for p in run.problems)


def test_run_dir_of_only_empty_files_names_each(tmp_path):
    (tmp_path / "rollouts.mcap").write_bytes(b"")
    (tmp_path / "rollouts-1.mcap").write_bytes(b"\x89MC")
    with pytest.raises(LogFileError, match="none of its 2 .mcap files") as err:
        read_mcap(tmp_path)
    assert "rollouts.mcap" in str(err.value) and "rollouts-1.mcap" in str(err.value)
