"""Hydra composition of every config group, schema validation, instantiation of the MPs."""

import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from hydra.utils import instantiate

import erl.config  # noqa: F401  (registers the schemas)
from erl.config import TrustRegionKind

ROOT = Path(__file__).resolve().parents[2]
CONF = str(ROOT / "conf")


def _compose(*overrides, hydra=False):
    with initialize_config_dir(version_base="1.3", config_dir=CONF):
        return compose("config", overrides=list(overrides), return_hydra_config=hydra)


def test_default_is_small_tce_bmp_on_dense_box_pushing():
    cfg = _compose()
    assert cfg.algo.name == "tce" and cfg.mp._target_ == "mp.bmp.BMP"
    assert cfg.task._target_ == "tasks.box_pushing.BoxPushingEnv" and cfg.task.reward == "dense"
    assert cfg.iterations <= 20 and cfg.algo.num_envs * cfg.algo.episodes_per_env <= 64
    assert cfg.logger.csv is not None and cfg.seed == 0 and cfg.device == "cpu"


@pytest.mark.parametrize("name,target,num_params", [("bmp", "mp.bmp.BMP", 7 * 6), ("promp", "mp.promp.ProMP", 7 * 8),
                                                     ("prodmp", "mp.prodmp.ProDMP", 7 * 9)])
def test_mp_group(name, target, num_params):
    cfg = _compose(f"mp={name}")
    assert cfg.mp._target_ == target
    mp = instantiate(cfg.mp, num_dof=7, duration=2.0)
    assert type(mp).__name__ == target.rsplit(".", 1)[1] and mp.num_params == num_params
    if name == "prodmp":
        assert (cfg.mp.num_basis, cfg.mp.alpha, cfg.mp.alpha_phase, cfg.mp.width_factor) == (8, 10.0, 3.0, 3.0)
        assert cfg.mp.auto_scale_basis and cfg.mp.weights_scale == cfg.mp.goal_scale == 0.3
    if name == "bmp":
        assert (cfg.mp.degree, cfg.mp.num_basis, cfg.mp.start, cfg.mp.end) == (3, 9, "pos+vel", "vel")


def test_algo_group_reference_values():
    tce = _compose("algo=tce", "budget=full").algo
    assert (tce.policy_lr, tce.critic_lr, tce.weight_decay) == (3e-4, 1e-3, 5e-5)
    assert (tce.policy_epochs, tce.critic_epochs, tce.num_envs, tce.episodes_per_env) == (50, 50, 38, 4)
    assert tce.trust_region == TrustRegionKind.kl and (tce.mean_bound, tce.cov_bound) == (0.05, 0.0005)
    assert tce.entropy_schedule.value == "linear" and tce.target_entropy == 0.0
    assert (tce.loss.num_points, tce.loss.interval, tce.loss.gamma, tce.loss.lmbda) == (25, 4, 1.0, 0.95)
    assert tce.policy.hidden == [128, 128] and tce.critic.hidden == [256, 256]
    bbrl = _compose("algo=bbrl", "budget=full").algo
    assert (bbrl.policy_lr, bbrl.critic_lr, bbrl.policy_epochs, bbrl.critic_epochs) == (3e-4, 3e-4, 20, 10)
    assert (bbrl.mean_bound, bbrl.cov_bound, bbrl.episodes_per_env) == (0.05, 0.001, 4)


def test_sparse_tasks_specialise_the_algo():
    sparse = _compose("algo=tce", "task=box_pushing_temporal_sparse", "budget=full")
    assert sparse.algo.policy_lr == 1e-4 and sparse.algo.episodes_per_env == 2
    assert sparse.task.reward == "temporal_sparse"
    assert _compose("algo=bbrl", "task=box_pushing_temporal_spatial_sparse", "budget=full").algo.episodes_per_env == 2
    assert _compose("algo=tce", "task=box_pushing_dense", "budget=full").algo.policy_lr == 3e-4


@pytest.mark.parametrize("budget", ["small", "full"])
def test_budget_group(budget):
    cfg = _compose(f"budget={budget}", "algo=bbrl")
    if budget == "small":
        assert cfg.iterations == 20 and cfg.algo.num_envs == 16 and cfg.algo.policy_epochs == 10
    else:
        assert cfg.iterations == 2000 and cfg.algo.num_envs == 38 and cfg.algo.policy_epochs == 20


@pytest.mark.parametrize("task,target", [("via_point", "tasks.via_point.ViaPointEnv"),
                                         ("box_pushing_dense", "tasks.box_pushing.BoxPushingEnv"),
                                         ("box_pushing_temporal_sparse", "tasks.box_pushing.BoxPushingEnv"),
                                         ("box_pushing_temporal_spatial_sparse", "tasks.box_pushing.BoxPushingEnv")])
def test_task_group(task, target):
    assert _compose(f"task={task}").task._target_ == target


def test_via_point_task_instantiates():
    env = instantiate(_compose("task=via_point").task, batch_size=[3], seed=0)
    assert env.num_steps == 100 and env.dt == 0.02


@pytest.mark.parametrize("choice,active", [("none", []), ("csv", ["csv"]), ("rerun", ["rerun"]), ("mcap", ["mcap"]),
                                           ("[csv,rerun]", ["csv", "rerun"]), ("[csv,rerun,mcap]", ["csv", "rerun", "mcap"])])
def test_logger_group(choice, active):
    cfg = _compose(f"logger={choice}")
    assert sorted(k for k, v in cfg.logger.items() if v is not None) == sorted(active)


@pytest.mark.parametrize("choice,target", [("local", "JoblibLauncher"), ("slurm", "SlurmLauncher")])
def test_launcher_group(choice, target):
    cfg = _compose(f"hydra/launcher={choice}", hydra=True)
    assert cfg.hydra.launcher._target_.endswith(target)


@pytest.mark.parametrize("override,key", [("mp.nbasis=3", "mp.nbasis"), ("algo.policy_lr=fast", "algo.policy_lr"),
                                          ("algo.trust_region=trpo", "algo.trust_region"), ("bogus=1", "bogus"),
                                          ("algo.loss.interval=1.5", "algo.loss.interval")])
def test_bad_keys_fail_naming_them(override, key):
    with pytest.raises(ConfigCompositionException) as err:
        _compose(override)
    text = str(err.value) + str(err.value.__cause__)
    assert key in text


def test_appended_key_fails_validation():
    cfg = _compose("+task.num_dofs=3")
    with pytest.raises(KeyError, match="task.num_dofs"):
        erl.config.validate(cfg)
    erl.config.validate(_compose("logger=[csv,rerun]", "mp=prodmp"))


def test_cli_bad_key_fails_before_any_work(tmp_path):
    res = subprocess.run(
        [sys.executable, "-m", "erl.train", "mp.nbasis=3", f"hydra.run.dir={tmp_path}/run"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )
    assert res.returncode != 0
    assert "mp.nbasis" in res.stderr
    assert not (tmp_path / "run" / "metrics.csv").exists()


def test_help_lists_the_yaml_options_of_each_group_and_no_schemas():
    import re

    res = subprocess.run([sys.executable, "-m", "erl.train", "--help"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0
    groups = dict(re.findall(r"^(mp|algo|task|logger|budget): (.+)$", res.stdout, flags=re.M))
    for group, listed in groups.items():
        assert listed.split(", ") == sorted(p.stem for p in (Path(CONF) / group).glob("*.yaml")), group
    assert len(groups) == 5 and "schema" not in res.stdout.split("== Config ==")[0]


def test_schema_names_are_not_options():
    with pytest.raises(Exception, match="bmp_schema"):
        _compose("mp=bmp_schema")


@pytest.mark.parametrize("override, key, allowed", [
    ("iterations=0", "iterations", ">= 1"),
    ("algo.num_envs=0", "algo.num_envs", ">= 1"),
    ("task=via_point task.dt=0", "task.dt", "> 0"),
    ("seed=-1", "seed", ">= 0"),
    ("eval_every=-1", "eval_every", ">= 0"),
    ("num_eval=-2", "num_eval", ">= 1"),
    ("checkpoint_every=-1", "checkpoint_every", ">= 1"),
    ("algo.policy_epochs=-1", "algo.policy_epochs", ">= 1"),
    ("algo.loss.gamma=nan", "algo.loss.gamma", "in \\(0, 1\\]"),
    ("algo.loss.lmbda=1.5", "algo.loss.lmbda", "in \\[0, 1\\]"),
    ("algo.policy_lr=inf", "algo.policy_lr", "finite number > 0"),
    ("algo.max_grad_norm=0", "algo.max_grad_norm", "null or a finite number > 0"),
    ("algo.policy.init_std=0", "algo.policy.init_std", "> 0"),
    ("mp.duration=-2", "mp.duration", "> 0"),
])
def test_values_out_of_range_are_named(override, key, allowed):
    cfg = _compose(*override.split())
    with pytest.raises(ValueError, match=f"config key '{key}' must be .*{allowed}"):
        erl.config.validate(cfg)


def test_every_default_config_is_in_range():
    for algo in ("bbrl", "tce"):
        for task in ("via_point", "box_pushing_dense", "box_pushing_temporal_sparse"):
            for budget in ("small", "full"):
                erl.config.validate(_compose(f"algo={algo}", f"task={task}", f"budget={budget}"))
