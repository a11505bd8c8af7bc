"""erl.replay: logged runs (MCAP or recording) replayed into a new .rrd, checked by reading it back."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from erl.logging import McapLogger, MultiLogger, RerunLogger, make_logger, read_rrd
from episode_fixtures import SYNTHETIC_RENDER, synthetic_episodes
from erl.logging.rerun_logger import rollout_path
from erl.replay import main

N, T, D, B = 2, 100, 7, 10
DT = 0.02
REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("run")
    episodes, body_names, geoms = synthetic_episodes(N, T, D, B, seed=5)
    pos_std = 0.1 * torch.rand(N, T, D, generator=torch.Generator().manual_seed(6))
    logger = MultiLogger(RerunLogger(run_dir, log_every=5, num_episodes=N, dt=DT),
                         McapLogger(run_dir, log_every=5, num_episodes=N, dt=DT))
    for it in range(11):
        td = episodes.clone()
        td["pos"] = td["pos"] + 0.01 * it
        logger.log_episodes(it, td, geoms=geoms, body_names=body_names, render=SYNTHETIC_RENDER, pos_std=pos_std, vel_std=pos_std)
        logger.log_scalar("train/success_rate", it / 10, step=it)
    logger.close()
    return run_dir, episodes, pos_std


def _episode_entities(rec):
    return {p for p in rec.entity_paths if p.count("/") == 3 and "/ep_" in p}


def test_replay_one_episode_from_mcap(run, tmp_path, capsys):
    run_dir, episodes, pos_std = run
    out = tmp_path / "ep.rrd"
    assert main([str(run_dir), "--iteration", "5", "--episode", "1", "--out", str(out)]) == 0
    assert "replayed 1 episode" in capsys.readouterr().out
    rec = read_rrd(out)
    assert _episode_entities(rec) == {rollout_path(5, 1)}
    t, v = rec.scalars(f"{rollout_path(5, 1)}/joints/pos/q3/actual", "sim_time")
    assert np.allclose(t, DT * np.arange(T + 1))
    assert np.array_equal(v[:, 0], (episodes["pos"][1, :, 3] + 0.05).double().numpy())
    _, band = rec.scalars(f"{rollout_path(5, 1)}/joints/pos/q3/mp", "sim_time")
    assert np.allclose(band[:, 1] - band[:, 0], 2 * pos_std[1, :, 3].double().numpy())
    steps, values = rec.scalars("/curves/train/success_rate", "iteration")
    assert steps.tolist() == list(range(11)) and np.allclose(values[:, 0], np.arange(11) / 10)
    assert {f"{rollout_path(5, 1)}/scene/rod", f"{rollout_path(5, 1)}/scene/rod/rod_geom"} <= rec.entity_paths


def test_replay_from_the_recording(run, tmp_path):
    run_dir = run[0]
    out = tmp_path / "last.rrd"
    assert main([str(run_dir / "rollouts.rrd"), "--iteration", "-1", "--out", str(out)]) == 0
    rec = read_rrd(out)
    assert _episode_entities(rec) == {rollout_path(10, k) for k in range(N)}
    original = read_rrd(run_dir / "rollouts.rrd")
    path = f"{rollout_path(10, 0)}/joints/vel/q0/actual"
    assert np.array_equal(rec.scalars(path)[1], original.scalars(path)[1])
    assert "/curves/train/success_rate" in rec.entity_paths


def test_replay_all_and_list(run, tmp_path, capsys):
    out = tmp_path / "all.rrd"
    assert main([str(run[0] / "rollouts.mcap"), "--out", str(out)]) == 0
    assert _episode_entities(read_rrd(out)) == {rollout_path(i, k) for i in (0, 5, 10) for k in range(N)}
    assert main([str(run[0]), "--list"]) == 0
    assert "iteration 10: episodes [0, 1]" in capsys.readouterr().out


def test_replay_errors(run, tmp_path, capsys):
    assert main([str(tmp_path / "missing"), "--out", str(tmp_path / "x.rrd")]) == 2
    assert "no such file" in capsys.readouterr().err
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not mcap")
    assert main([str(bad), "--out", str(tmp_path / "x.rrd")]) == 2
    assert f"{bad}: not an MCAP file" in capsys.readouterr().err
    wrong = tmp_path / "notes.txt"
    wrong.write_text("hello")
    assert main([str(wrong), "--out", str(tmp_path / "x.rrd")]) == 2
    assert main([str(run[0]), "--iteration", "3", "--out", str(tmp_path / "x.rrd")]) == 1
    assert "logged iterations: [0, 5, 10]" in capsys.readouterr().err


def test_make_logger_factory(tmp_path):
    assert make_logger("none", tmp_path) is None
    multi = make_logger(["rerun", "mcap"], tmp_path, log_every=3, num_episodes=1, dt=DT, chunk_size=4096)
    assert isinstance(multi, MultiLogger) and [type(x) for x in multi.loggers] == [RerunLogger, McapLogger]
    assert multi.loggers[1].chunk_size == 4096 and multi.should_log(3) and not multi.should_log(4)
    multi.close()
    with pytest.raises(ValueError, match="unknown logger"):
        make_logger("tensorboardx", tmp_path)


def test_module_cli_without_display(run, tmp_path):
    out = tmp_path / "cli.rrd"
    proc = subprocess.run(
        [sys.executable, "-m", "erl.replay", str(run[0]), "-i", "0", "-e", "0", "-o", str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=120, env={"PATH": "/usr/bin:/bin", "DISPLAY": ""},
    )
    assert proc.returncode == 0, proc.stderr
    assert _episode_entities(read_rrd(out)) == {rollout_path(0, 0)}
    verify = subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(out)], capture_output=True,
                            text=True, timeout=120)
    assert verify.returncode == 0, verify.stderr


def test_viewer_listens_on_localhost_and_opens_the_finished_file(run, monkeypatch, capsys):
    import erl.replay as replay_mod

    calls = []

    class FakePopen:
        def __init__(self, cmd, **kwargs):
            calls.append(cmd)

    monkeypatch.setenv("DISPLAY", ":0")
    monkeypatch.setattr(subprocess, "Popen", FakePopen)
    run_dir, _, _ = run
    assert main([str(run_dir / "rollouts.mcap"), "--iteration", "-1", "--episode", "0"]) == 0
    (cmd,) = calls
    assert cmd[cmd.index("--bind") + 1] == "127.0.0.1" and cmd[cmd.index("--port") + 1] == "9876"
    written = Path(cmd[-1])
    assert written.suffix == ".rrd" and written.stat().st_size > 0  # complete before the viewer starts
    assert _episode_entities(read_rrd(written)) == {rollout_path(10, 0)}
    assert "listening on 127.0.0.1:9876" in capsys.readouterr().out
    calls.clear()
    assert main([str(run_dir / "rollouts.mcap"), "--iteration", "-1", "--bind", "0.0.0.0", "--port", "9999"]) == 0
    assert calls[0][calls[0].index("--bind") + 1] == "0.0.0.0" and "9999" in calls[0]


def test_no_display_fails_at_once_and_suggests_out(run, monkeypatch, capsys):
    import time

    import erl.replay as replay_mod

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(replay_mod.sys, "platform", "linux")
    monkeypatch.setattr(subprocess, "Popen", lambda *a, **k: pytest.fail("a viewer was started"))
    run_dir, _, _ = run
    t0 = time.perf_counter()
    assert main([str(run_dir / "rollouts.mcap")]) == 2
    assert time.perf_counter() - t0 < 10
    err = capsys.readouterr().err
    assert "no display" in err and "--out" in err
