"""A run records the erl that made it (version, commit, uncommitted changes) in its directory and its
checkpoint; a checkpoint whose config today's schemas refuse is refused naming both versions."""

import copy
import json
import subprocess
from importlib import metadata
from pathlib import Path

import pytest
import torch

from erl.run import provenance as prov
from erl.run.checkpoint import CHECKPOINT_NAME, CheckpointConfigError, CheckpointError, load_checkpoint
from erl.run.safe_config import UnsafeConfigError
from short_runs import train_via_point, via_point_config

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[2]
TINY = ("algo=bbrl", "mp=bmp", "iterations=1", "eval_every=0", "algo.policy_epochs=1", "algo.critic_epochs=1")
#: the record of an erl other than this one, as a checkpoint of another version holds it
OTHER = {"erl_version": "0.0.9", "commit": "f" * 40, "dirty": False}


def _git(*args: str) -> str:
    return subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True, check=True).stdout.strip()


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("provenance") / "run"
    train_via_point(run_dir, *TINY)
    return run_dir


def test_a_run_directory_records_version_and_commit(run):
    """version.json and the checkpoint name this checkout's HEAD (read here with git itself), its
    dirty state and the installed version; a resumed run adds its own record, keeping the first."""
    expected = {"erl_version": metadata.version("erl"), "commit": _git("rev-parse", "HEAD"),
                "dirty": bool(_git("status", "--porcelain", "--untracked-files=no"))}
    assert json.loads((run / "version.json").read_text()) == [{"iteration": 0, **expected}]
    assert load_checkpoint(run)["version"] == expected
    train_via_point(run, *TINY[:2], "iterations=2", "extend=true", *TINY[3:])
    records = json.loads((run / "version.json").read_text())
    assert [r["iteration"] for r in records] == [0, 1] and all({**r, "iteration": 0} == records[0] for r in records)


def test_outside_a_checkout_of_its_own_the_commit_is_unknown(tmp_path, monkeypatch):
    monkeypatch.setattr(prov, "_SOURCE_ROOT", tmp_path)
    prov.provenance.cache_clear()
    try:
        assert prov.provenance()["commit"] == prov.UNKNOWN and prov.provenance()["dirty"] is None
    finally:
        prov.provenance.cache_clear()


def _tampered(run: Path, tmp_path: Path, change) -> Path:
    """A copy of ``run``'s checkpoint written by :data:`OTHER`, its config changed by ``change``."""
    state = torch.load(run / CHECKPOINT_NAME, weights_only=True)
    config = copy.deepcopy(state["config"])
    change(config)
    out = tmp_path / "other"
    out.mkdir()
    torch.save({**state, "config": config, "version": OTHER}, out / CHECKPOINT_NAME)
    return out


@pytest.mark.parametrize("change, key", [
    (lambda c: c["algo"].update(no_such_key=1), "algo.no_such_key"),
    (lambda c: c["algo"]["loss"].update(_target_="erl.bbrl.BBRLLoss"), "algo.loss._target_"),  # a module's old path
    (lambda c: c["algo"].pop("kinodynamic"), "algo.kinodynamic"),  # a key today's schema declares
])
def test_a_checkpoint_that_does_not_validate_is_refused_naming_both_versions(run, tmp_path, change, key):
    other = _tampered(run, tmp_path, change)
    with pytest.raises(CheckpointConfigError) as err:
        load_checkpoint(other)
    message = str(err.value)
    assert isinstance(err.value, CheckpointError) and isinstance(err.value, UnsafeConfigError)
    assert f"'{key}'" in message and str(other / CHECKPOINT_NAME) in message
    assert "written by erl 0.0.9 (commit ffffffffffff)" in message
    assert f"this is erl {metadata.version('erl')} (commit {_git('rev-parse', 'HEAD')[:12]}" in message


def test_resuming_such_a_checkpoint_is_refused(run, tmp_path):
    from hydra import compose, initialize_config_dir

    from erl.run.paths import conf_dir
    from erl.train import train
    from short_runs import VIA_POINT

    other = _tampered(run, tmp_path, lambda c: c["algo"].update(no_such_key=1))
    with initialize_config_dir(version_base="1.3", config_dir=str(conf_dir())):
        cfg = compose("config", overrides=[*VIA_POINT, *TINY])
    with pytest.raises(CheckpointConfigError, match=r"algo\.no_such_key.*erl 0\.0\.9"):
        train(cfg, other)


def test_a_checkpoint_without_a_version_is_refused(run, tmp_path):
    state = torch.load(run / CHECKPOINT_NAME, weights_only=True)
    del state["version"]
    torch.save(state, tmp_path / CHECKPOINT_NAME)
    with pytest.raises(CheckpointError, match=r"did not record its version, and this is erl \S+ \(commit"):
        load_checkpoint(tmp_path)


def test_a_recorded_config_names_the_version_that_wrote_it(tmp_path):
    from erl.run.safe_config import recorded_config

    config = via_point_config()
    recorded_config(config, tmp_path / "config.yaml", written_by=OTHER)  # a valid one reads as it is
    del config["task"]["num_dof"]
    with pytest.raises(UnsafeConfigError, match=r"'task\.num_dof' is missing.*written by erl 0\.0\.9"):
        recorded_config(config, tmp_path / "config.yaml", written_by=OTHER)
