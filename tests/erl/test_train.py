"""End-to-end training on the cheap task: learning, resume, NaN guard, sweep and plot."""

import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

import erl.run.config  # noqa: F401
from erl.run.checkpoint import load_checkpoint
from erl.collect.episodic_env import EpisodicEnv
from erl.run.metrics import read_metrics
from erl.run.optim import NonFiniteError
from erl.train import train
from short_runs import without_perf

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[2]

# a few seconds per run: 64 episodes per iteration, looser trust region and higher lr than the paper
FAST = [
    "task=via_point", "logger=csv", "progress=false", "eval_every=0",
    "algo.num_envs=16", "algo.episodes_per_env=4", "algo.policy_epochs=20", "algo.critic_epochs=20",
    "algo.policy_lr=1e-3", "algo.critic_lr=1e-3", "algo.mean_bound=0.2", "algo.cov_bound=0.02",
    "algo.policy.init_std=0.5", "algo.critic.hidden=[64,64]", "algo.entropy_schedule=null",
]


def _cfg(*overrides):
    with initialize_config_dir(version_base="1.3", config_dir=str(ROOT / "conf")):
        return compose("config", overrides=FAST + list(overrides))


@pytest.mark.long
@pytest.mark.parametrize("mp", ["bmp", "promp", "prodmp"])
@pytest.mark.parametrize("algo", ["tce", "bbrl"])
def test_learns_on_via_point(tmp_path, algo, mp):
    train(_cfg(f"algo={algo}", f"mp={mp}", "iterations=16"), tmp_path)
    rows = read_metrics(tmp_path / "metrics.csv")
    assert [int(r["iteration"]) for r in rows] == list(range(16))
    first = sum(r["train/return"] for r in rows[:3]) / 3
    last = sum(r["train/return"] for r in rows[-3:]) / 3
    assert last > first + 0.1 * abs(first), (first, last)
    for key in ("train/success_rate", "loss/policy", "loss/critic", "diag/kl", "diag/entropy", "perf/interactions_per_s"):
        assert key in rows[0]


def test_resume_after_interruption_matches_uninterrupted_run(tmp_path, monkeypatch):
    overrides = ["algo=tce", "mp=bmp", "iterations=7", "checkpoint_every=3", "eval_every=2", "num_eval=8",
                 "algo.policy_epochs=3", "algo.critic_epochs=3"]
    full, broken = tmp_path / "full", tmp_path / "broken"
    train(_cfg(*overrides), full)

    calls = {"n": 0}
    original = EpisodicEnv._step

    def dying_step(self, tensordict):
        if self.batch_size[0] == 64:  # the training batch (16 envs x 4), not the 8 evaluation episodes
            calls["n"] += 1
            if calls["n"] == 6:  # killed during iteration 5, after the checkpoint of iteration 3
                raise KeyboardInterrupt
        return original(self, tensordict)

    monkeypatch.setattr(EpisodicEnv, "_step", dying_step)
    with pytest.raises(KeyboardInterrupt):
        train(_cfg(*overrides), broken)
    assert load_checkpoint(broken)["iteration"] == 3
    rows_before = read_metrics(broken / "metrics.csv")
    assert len(rows_before) == 4  # row 3 was written after the checkpoint: it is dropped and recomputed
    monkeypatch.setattr(EpisodicEnv, "_step", original)
    train(_cfg(*overrides), broken)  # same command: resumes automatically from the checkpoint

    a, b = read_metrics(full / "metrics.csv"), read_metrics(broken / "metrics.csv")
    assert [int(r["iteration"]) for r in b] == list(range(7))  # no loss, no duplicates
    assert without_perf(a) == without_perf(b)
    pa, pb = load_checkpoint(full)["policy"], load_checkpoint(broken)["policy"]
    assert all(torch.equal(pa[k], pb[k]) for k in pa)


def test_resume_refuses_a_different_config(tmp_path):
    train(_cfg("iterations=1", "algo.policy_epochs=1", "algo.critic_epochs=1"), tmp_path)
    with pytest.raises(ValueError, match="algo.policy_lr"):
        train(_cfg("iterations=2", "algo.policy_epochs=1", "algo.critic_epochs=1", "algo.policy_lr=0.5"), tmp_path)
    train(_cfg("iterations=1", "algo.policy_epochs=1", "algo.critic_epochs=1", "algo.policy_lr=0.5", "resume=false"),
          tmp_path)


def test_a_finished_run_keeps_its_config_file(tmp_path):
    """Running a finished run's command again does nothing, and leaves its config.yaml as it was
    (the config it was trained with), not rewritten in today's schema."""
    args = ("iterations=1", "algo.policy_epochs=1", "algo.critic_epochs=1")
    train(_cfg(*args), tmp_path)
    path = tmp_path / "config.yaml"
    marked = path.read_text() + "# trained with an earlier version\n"
    path.write_text(marked)
    train(_cfg(*args), tmp_path)
    assert path.read_text() == marked
    train(_cfg("iterations=2", "extend=true", *args[1:]), tmp_path)  # trained on: its config is today's
    assert "earlier version" not in path.read_text() and "iterations: 2" in path.read_text()


def test_the_committed_checkpoints_resume_with_their_command():
    """The committed box-pushing sweep's TCE+BMP seed-0 checkpoint (migrated to today's schemas by
    scripts/migrate_docs_results_once.py): the resume check (``config_diff``) finds its config equal
    to today's for the command that made it, and names a key set otherwise."""
    from omegaconf import OmegaConf

    from erl.run.checkpoint import config_diff

    run = ROOT / "docs/results/box_pushing_medium/runs/tce_bmp_box_pushing_dense/seed_0"
    old = load_checkpoint(run)["config"]
    command = ["seed=0", "algo=tce", "mp=bmp", "task=box_pushing_dense", "iterations=329", "name=experiments_box_pushing",
               "budget=full", "eval_every=10", "checkpoint_every=10", "num_threads=1", "task.num_threads=1",
               "progress=false"]
    with initialize_config_dir(version_base="1.3", config_dir=str(ROOT / "conf")):
        for extra, changed in (([], None), (["algo.bound_acc=true"], "algo.bound_acc"),
                               (["algo.max_acc=[1.0]"], "algo.max_acc"), (["algo.kinodynamic=hard"], "algo.kinodynamic"),
                               (["algo.kinodynamic_scale=relative"], "algo.kinodynamic_scale")):
            new = OmegaConf.to_container(compose("config", overrides=command + extra), resolve=True, enum_to_str=True)
            diff = config_diff(old, new)
            assert diff == [] if changed is None else [d.split(":")[0] for d in diff] == [changed], diff


def test_the_committed_replanning_runs_resume_with_their_command():
    """Each committed replanning run's checkpoint is of the config its sweep's command composes today."""
    from omegaconf import OmegaConf

    from erl.experiments.common import load_config
    from erl.experiments.replanning import sweep_command
    from erl.run.checkpoint import config_diff
    from erl.run.preflight import job_overrides

    runs = ROOT / "docs/results/replanning_medium/runs"
    cmd = sweep_command(load_config("replanning", "medium"), runs)
    jobs = job_overrides([c for c in cmd[cmd.index("erl.train") + 2:] if not c.startswith(("hydra.", "hydra/"))])
    checked = 0
    with initialize_config_dir(version_base="1.3", config_dir=str(ROOT / "conf")):
        for job in jobs:
            values = dict(o.split("=", 1) for o in job)
            run = runs / f"replan_{'None' if values['algo.replan_every'] == 'null' else values['algo.replan_every']}" \
                / f"seed_{values['seed']}"
            ckpt = load_checkpoint(run) if (run / "checkpoint.pt").exists() else None
            if ckpt is None:
                continue
            new = OmegaConf.to_container(compose("config", overrides=job), resolve=True, enum_to_str=True)
            assert config_diff(ckpt["config"], new) == [], run
            checked += 1
    assert checked >= 2


def test_nan_stops_the_run_naming_the_tensor(tmp_path, monkeypatch):
    from tasks.via_point import ViaPointEnv

    original = ViaPointEnv.run_episodes

    def nan_rewards(self, pos, vel):
        out = original(self, pos, vel)
        out["reward"][0, 3] = float("nan")
        out["episode_return"] = out["reward"].sum(-1)
        return out

    monkeypatch.setattr(ViaPointEnv, "run_episodes", nan_rewards)
    with pytest.raises(NonFiniteError, match="batch/reward"):
        train(_cfg("iterations=2"), tmp_path)


@pytest.mark.long
def test_multirun_sweep_and_plot(tmp_path):
    sweep = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "erl.train", "-m", "mp=bmp,prodmp", "seed=0", "iterations=2",
           "algo.num_envs=4", "algo.episodes_per_env=2", "algo.policy_epochs=1", "algo.critic_epochs=1",
           "eval_every=1", "num_eval=4", "progress=false", "task=via_point", f"hydra.sweep.dir={sweep}"]
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    runs = sorted(p.parent for p in sweep.rglob("metrics.csv"))
    # each job's directory: its choices, then the overrides that change the run, sorted (not the seed,
    # iterations, eval_every or progress)
    changed = ",algo.critic_epochs=1,algo.episodes_per_env=2,algo.num_envs=4,algo.policy_epochs=1,num_eval=4"
    assert [p.parent.name + "/" + p.name for p in runs] == [f"tce_bmp_via_point{changed}/seed_0",
                                                          f"tce_prodmp_via_point{changed}/seed_0"]
    for run in runs:
        assert (run / "config.yaml").exists() and (run / "checkpoint.pt").exists()
        rows = read_metrics(run / "metrics.csv")
        assert len(rows) == 2 and "eval/success_rate" in rows[-1]
    res = subprocess.run([sys.executable, "-m", "erl.plot", str(sweep), "--metric", "train/return"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-3000:]
    png = sweep / "train_return.png"
    assert png.exists() and png.stat().st_size > 1000


@pytest.mark.parametrize("logger", ["none", "rerun", "[mcap]"])
def test_metrics_csv_is_written_whichever_loggers_are_chosen(tmp_path, logger):
    small = ["iterations=2", "algo.policy_epochs=1", "algo.critic_epochs=1", f"logger={logger}"]
    train(_cfg(*small), tmp_path)
    assert [int(r["iteration"]) for r in read_metrics(tmp_path / "metrics.csv")] == [0, 1]
