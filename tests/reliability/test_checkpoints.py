"""Checkpoints a run directory may hold: crafted, corrupt, foreign or half-written ones."""

import os
import pickle
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

import erl.run.config  # noqa: F401
from erl.run.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from erl.run.metrics import read_metrics
from erl.train import train

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[2]
TINY = ["task=via_point", "logger=csv", "progress=false", "eval_every=0", "algo=bbrl", "mp=bmp",
        "algo.num_envs=4", "algo.episodes_per_env=2", "algo.policy_epochs=1", "algo.critic_epochs=1",
        "algo.critic.hidden=[8]", "iterations=2"]


def _cfg(*overrides):
    with initialize_config_dir(version_base="1.3", config_dir=str(ROOT / "conf")):
        return compose("config", overrides=TINY + list(overrides))


class _RunsCode:
    """A pickle payload: unpickling it calls ``Path.touch(marker)``."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def _write_malicious(run_dir: Path, marker: Path) -> None:
    # a plain pickle and a torch zip file: both must be refused without running the payload
    torch.save({"iteration": 0, "config": {}, "policy": _RunsCode(marker)}, run_dir / "checkpoint.pt")


def test_malicious_checkpoint_is_refused_and_not_executed(tmp_path):
    marker = tmp_path / "pwned"
    _write_malicious(tmp_path, marker)
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(tmp_path)
    assert not marker.exists(), "the crafted checkpoint ran code"
    msg = str(err.value)
    assert str(tmp_path / "checkpoint.pt") in msg and "refused" in msg and "resume=false" in msg


def test_raw_pickle_checkpoint_is_refused(tmp_path):
    marker = tmp_path / "pwned"
    with open(tmp_path / "checkpoint.pt", "wb") as f:
        pickle.dump(_RunsCode(marker), f)
    with pytest.raises(CheckpointError, match="refused"):
        load_checkpoint(tmp_path)
    assert not marker.exists()


def test_auto_resume_refuses_malicious_checkpoint_from_cli(tmp_path):
    """The same command run again in a run dir someone planted a pickle in: refused, nothing executed."""
    marker = tmp_path / "pwned"
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    _write_malicious(run_dir, marker)
    proc = subprocess.run(
        [sys.executable, "-m", "erl.train", *TINY, f"hydra.run.dir={run_dir}"],
        cwd=ROOT, capture_output=True, text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert proc.returncode != 0
    assert "CheckpointError" in proc.stderr and "refused" in proc.stderr, proc.stderr[-2000:]
    assert not marker.exists()


@pytest.mark.parametrize("content, words", [
    (b"", "empty"),
    (b"\x00garbage\xff" * 50, "corrupt"),
    (None, "truncated"),  # the first half of a real checkpoint
])
def test_corrupt_checkpoint_names_file(tmp_path, content, words):
    if content is None:
        train(_cfg(), tmp_path)
        data = (tmp_path / "checkpoint.pt").read_bytes()
        content = data[: len(data) // 2]
    (tmp_path / "checkpoint.pt").write_bytes(content)
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(tmp_path)
    msg = str(err.value)
    assert str(tmp_path / "checkpoint.pt") in msg and "resume=false" in msg
    assert words in msg, msg


@pytest.mark.parametrize("state, words", [
    ([1, 2, 3], "list"),
    ({"policy": {}}, "lacks"),
    ({k: 0 for k in ("iteration", "interactions", "wall_time", "config", "policy", "critic", "trust_region",
                     "policy_opt", "critic_opt", "policy_sched", "critic_sched")}, "config must be a dict"),
])
def test_foreign_checkpoint_names_what_is_missing(tmp_path, state, words):
    torch.save(state, tmp_path / "checkpoint.pt")
    with pytest.raises(CheckpointError, match=words):
        load_checkpoint(tmp_path)


def test_train_checkpoint_loads_weights_only_and_resumes(tmp_path):
    train(_cfg(), tmp_path)
    # the file itself passes torch's safe loader, independently of erl's wrapper
    state = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert state["iteration"] == 2
    with pytest.raises(ValueError, match=r"iterations=2 \(2 trained\).*iterations=3. Pass extend=true"):
        train(_cfg("iterations=3"), tmp_path)  # a resume never changes the budget silently
    train(_cfg("iterations=3", "extend=true"), tmp_path)
    assert load_checkpoint(tmp_path)["iteration"] == 3
    assert [int(r["iteration"]) for r in read_metrics(tmp_path / "metrics.csv")] == [0, 1, 2]


def test_save_refuses_objects_that_would_not_load_safely(tmp_path):
    with pytest.raises(TypeError, match=r"state\['policy'\]\[0\].*_RunsCode"):
        save_checkpoint(tmp_path, {"policy": [_RunsCode(tmp_path / "x")]})
    assert not (tmp_path / "checkpoint.pt").exists()


def test_stale_temp_files_are_removed_on_start(tmp_path):
    for name in ("checkpoint.pt.tmp", "metrics.csv.tmp"):
        (tmp_path / name).write_bytes(b"half written")
    (tmp_path / "notes.tmp").write_text("a user's file")  # not erl's: kept
    train(_cfg(), tmp_path)
    assert not (tmp_path / "checkpoint.pt.tmp").exists() and not (tmp_path / "metrics.csv.tmp").exists()
    assert (tmp_path / "notes.tmp").read_text() == "a user's file"


def test_a_shorter_budget_never_reuses_a_longer_run_silently(tmp_path):
    train(_cfg(), tmp_path)  # iterations=2
    with pytest.raises(ValueError, match=r"holds a run of iterations=2 .* asks for iterations=1"):
        train(_cfg("iterations=1"), tmp_path)
    with pytest.raises(ValueError, match=r"needs iterations >= the 2 already trained"):
        train(_cfg("iterations=1", "extend=true"), tmp_path)
    train(_cfg("iterations=1", "resume=false"), tmp_path)  # starting over is explicit
    assert [int(r["iteration"]) for r in read_metrics(tmp_path / "metrics.csv")] == [0]


def test_a_run_whose_checkpoint_went_missing_is_not_wiped(tmp_path):
    train(_cfg("checkpoint_every=1"), tmp_path)  # 2 iterations, checkpointed
    (tmp_path / "checkpoint.pt").unlink()
    with pytest.raises(FileNotFoundError, match=r"holds 2 iterations but .*checkpoint.pt is missing.*resume=false"):
        train(_cfg("checkpoint_every=1"), tmp_path)
    assert len(read_metrics(tmp_path / "metrics.csv")) == 2  # kept
    train(_cfg("checkpoint_every=1", "resume=false"), tmp_path)  # starting over is explicit


def test_a_checkpoint_from_before_an_added_key_resumes_when_the_key_has_its_old_behaviour():
    from erl.run.checkpoint import config_diff

    old = {"seed": 0, "algo": {"name": "tce", "policy_lr": 3e-4}}
    new = {"seed": 0, "algo": {"name": "tce", "policy_lr": 3e-4, "kinodynamic": "none", "kinodynamic_coeff": 1.0,
                               "max_vel": None}}
    assert config_diff(old, new) == []
    new["algo"]["kinodynamic"] = "penalty"  # a different behaviour is a different run
    assert config_diff(old, new) == ["algo.kinodynamic: '<missing>' -> 'penalty'"]
