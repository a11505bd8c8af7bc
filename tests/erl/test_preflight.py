"""erl.run.preflight: a multirun checks every job's config before the first job starts; the jobs are
those Hydra's basic sweeper launches (its own expansion is the reference)."""

import subprocess
import sys
from pathlib import Path

import pytest
from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
from hydra.core.override_parser.overrides_parser import OverridesParser

from erl.run.preflight import check_sweep, job_overrides

ROOT = Path(__file__).resolve().parents[2]
VIA_POINT = ["task=via_point", "iterations=1", "algo.num_envs=4", "algo.episodes_per_env=2", "algo.policy_epochs=1",
             "algo.critic_epochs=1", "eval_every=0", "progress=false"]


@pytest.mark.parametrize("overrides", [
    ["mp=bmp,promp,prodmp", "seed=0,1,2,3"],
    ["seed=range(0,3)", "algo=tce", "algo.replan_every=null,25", "task.reward=choice(dense,temporal_sparse)"],
    ["algo.max_vel=[1.0,2.0]", "name=x"],
])
def test_jobs_are_those_hydras_sweeper_launches(overrides):
    reference = BasicSweeper.split_arguments(OverridesParser.create().parse_overrides(overrides), None)[0]
    assert job_overrides(overrides) == reference


def test_every_failing_job_is_named_with_its_reason():
    with pytest.raises(ValueError) as err:
        check_sweep([*VIA_POINT, "mp=bmp,promp,prodmp", "algo.replan_every=25", "algo.kinodynamic=none,hard",
                     "algo.condition_on=desired", "algo.max_vel=[1.0]"])
    text = str(err.value)
    assert text.startswith("3 of the sweep's 6 jobs would fail before training, so none was started")
    assert "mp=promp algo.replan_every=25 algo.kinodynamic=none" in text and "ProMP cannot meet boundary" in text
    assert "mp=prodmp algo.replan_every=25 algo.kinodynamic=hard" in text and "ProDMP has none" in text
    assert "mp=bmp algo.replan_every=25 algo.kinodynamic=none" not in text  # the jobs that would run are not listed
    check_sweep([*VIA_POINT, "mp=bmp,prodmp", "algo.replan_every=null,25"])  # all four would run


def test_a_device_this_machine_lacks_fails_the_sweep():
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has a CUDA device")
    with pytest.raises(ValueError, match=r"(?s)2 of the sweep's 2 jobs.*device='cuda'"):
        check_sweep([*VIA_POINT, "seed=0,1", "device=cuda"])


def test_a_multirun_with_a_bad_job_starts_none(tmp_path):
    sweep = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "erl.train", "-m", *VIA_POINT, "mp=bmp,promp", "algo.replan_every=25",
           f"hydra.sweep.dir={sweep}"]
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 2, res.stderr[-3000:]
    assert "1 of the sweep's 2 jobs would fail" in res.stderr and "mp=promp" in res.stderr
    assert not sweep.exists()  # not even the BMP job ran


@pytest.mark.long
def test_the_jobs_of_a_checked_sweep_keep_their_name(tmp_path):
    """Composing the jobs for the check must not rename them: Hydra's job log is ``<job name>.log``
    (erl.train's ``train.log``, which erl.train's clean-up of a failed run directory looks for)."""
    sweep = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "erl.train", "-m", *VIA_POINT, "seed=0,1", f"hydra.sweep.dir={sweep}",
           "hydra.sweep.subdir=seed_${seed}"]
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    for seed in (0, 1):
        job = sweep / f"seed_{seed}"
        assert (job / "train.log").exists() and not (job / "app.log").exists(), sorted(p.name for p in job.iterdir())
        assert "name: train\n" in (job / ".hydra" / "hydra.yaml").read_text()


def test_the_sweepers_configured_params_are_checked_too(capsys):
    """A sweep set in a config file (``hydra.sweeper.params``) goes before the command line's, as in
    Hydra's basic sweeper."""
    from omegaconf import OmegaConf

    from erl.run.preflight import SweepPreflight

    config = OmegaConf.create({"hydra": {"sweeper": {"params": {"mp": "bmp,promp"}},
                                         "overrides": {"task": [*VIA_POINT, "algo.replan_every=25"]}}})
    with pytest.raises(SystemExit) as stop:
        SweepPreflight().on_multirun_start(config)
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert "1 of the sweep's 2 jobs would fail" in err and "  mp=promp task=via_point" in err
