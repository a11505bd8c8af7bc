"""skip_train=true redraws only: the box-pushing, kinodynamic and replanning reports are drawn from
the runs' metrics.csv and the CSVs an earlier final evaluation wrote; nothing is evaluated or
measured again and those files are left byte for byte (final_eval=true evaluates again)."""

from __future__ import annotations

import json

import pytest

import erl.evaluate
import erl.experiments.final_evaluation as fe
from erl.experiments import box_pushing, kinodynamic, replanning
from erl.experiments.common import load_config, save_json, save_table
from erl.run.metrics import MetricsLogger

REPORTS = {  # experiment: (module, run directories under the sweep)
    "box_pushing": (box_pushing, ["tce_bmp_box_pushing_dense", "bbrl_prodmp_box_pushing_dense"]),
    "kinodynamic": (kinodynamic, ["none", "penalty", "hard"]),
    "replanning": (replanning, ["replan_None", "replan_25"]),
}


def _forbid(*_, **__):
    raise AssertionError("skip_train=true evaluated or measured something")


@pytest.fixture
def no_evaluation(monkeypatch):
    """Every way a report evaluates checkpoints or measures the task again raises."""
    for target, name in ((erl.evaluate, "evaluate_runs"), (erl.evaluate, "evaluate_run"), (fe, "final_evaluation"),
                         (kinodynamic, "final_evaluation"), (replanning, "final_evaluation"),
                         (replanning, "continuity"), (box_pushing, "velocity_profiles")):
        monkeypatch.setattr(target, name, _forbid, raising=False)
    monkeypatch.setattr(box_pushing, "final_evaluation", _forbid, raising=False)


def _sweep(root, groups):
    for group in groups:
        for seed in (0, 1):
            logger = MetricsLogger(root / group / f"seed_{seed}")
            for it in range(4):
                logger.log_metrics({"train/interactions": 1000 * (it + 1), "train/success_rate": 0.1 * it,
                                    "eval/success_rate": 0.2 * it, "train/return": -10.0 + it,
                                    "train/vel_violation_rate": 0.0}, step=it)
            logger.flush()
            (root / group / f"seed_{seed}" / "checkpoint.pt").write_bytes(b"not a checkpoint")  # must stay unread


def _stored(name, modes, out):
    """An earlier evaluation's files: CSVs of 6 digits, the JSON with the exact numbers."""
    per_seed = [{"mode": m, "seed": k, "episodes": 256, "interactions": 4000, "success_rate": (100 + k) / 256,
                 "return": -83.52358818054199, "success_ci95_low": 0.3, "success_ci95_high": 0.7}
                for m in modes for k in (0, 1)]
    per_mode = [{"mode": m, "seeds": 2, "episodes_per_seed": 256, "success_rate": 100.5 / 256,
                 "success_ci95_low": 100 / 256, "success_ci95_high": 101 / 256, "return": -83.52358818054199}
                for m in modes]
    files = {f"{name}_final_eval_seeds.csv": per_seed, f"{name}_final_eval.csv": per_mode}
    extra = {}
    if name == "replanning":
        diffs = [{"mode": modes[0], "minus": modes[1], "key": "success_rate", "difference": 0.0390625,
                  "ci95_low": -0.0166015625, "ci95_high": 0.083984375, "seeds": 2, "seeds_minus": 2}]
        gaps = [{"mp": "bmp", "condition_on": "measured", "decisions": 4, "episodes": 4, "max_pos_gap": 1.234567891e-17,
                 "max_vel_gap": 0.0, "dtype": "float64"}]
        files.update({"replanning_final_eval_differences.csv": diffs, "replanning_continuity.csv": gaps})
        extra = {"final_differences": diffs, "continuity": gaps}
    if name == "box_pushing":
        (out / box_pushing.PROFILE_CSV).parent.mkdir(parents=True, exist_ok=True)
        (out / box_pushing.PROFILE_CSV).write_text(
            "mp,time,velocity,source\nbmp,0.0,0.0,stored\nbmp,2.0,0.0,stored\nprodmp,0.0,0.0,stored\nprodmp,2.0,0.5,stored\n")
        files[box_pushing.PROFILE_CSV] = None
    for file, rows in files.items():
        if rows is not None:
            save_table(out / file, rows)
    save_json(out / f"{name}.json", {"final_evaluation": per_mode, **extra})
    return {file: (out / file).read_bytes() for file in files}, per_mode, extra


def _modes(name, groups):
    return [f"{g.split('_')[0]}_{g.split('_')[1]}" for g in groups] if name == "box_pushing" else groups


@pytest.mark.parametrize("name", sorted(REPORTS))
def test_skip_train_evaluates_nothing_and_keeps_the_final_evaluation_files(name, tmp_path, no_evaluation):
    module, groups = REPORTS[name]
    _sweep(tmp_path / "sweep", groups)
    out = tmp_path / "out"
    before, per_mode, extra_json = _stored(name, _modes(name, groups), out)
    s = load_config(name, "medium", skip_train=True, sweep_dir=str(tmp_path / "sweep"), results_dir=str(out))
    assert s["final_eval_episodes"] == 256  # the size evaluates after training
    result = module.run(s, tmp_path / "unused")
    for file, data in before.items():
        assert (out / file).read_bytes() == data, file
    assert result["final_evaluation"] == per_mode  # the JSON's exact numbers, not the CSV's 6 digits
    written = json.loads((out / f"{name}.json").read_text())
    assert written["final_evaluation"] == per_mode
    for key, value in extra_json.items():
        assert written[key] == value
    assert result["table"]  # the tables are drawn from the metrics


def test_replanning_figure_takes_the_stored_final_evaluation(tmp_path, no_evaluation, monkeypatch):
    groups = REPORTS["replanning"][1]
    _sweep(tmp_path / "sweep", groups)
    out = tmp_path / "out"
    _stored("replanning", groups, out)
    drawn = {}

    def plot(curves, path, s, final=None):
        drawn["final"] = final
        return path

    monkeypatch.setattr(replanning, "plot", plot)
    replanning.run(load_config("replanning", "medium", skip_train=True, sweep_dir=str(tmp_path / "sweep"),
                               results_dir=str(out)), tmp_path)
    assert [(r["mode"], r["success_rate"]) for r in drawn["final"]] == [(m, pytest.approx(100.5 / 256, rel=1e-5))
                                                                       for m in groups]


def test_final_eval_true_evaluates_again_with_skip_train(tmp_path, monkeypatch):
    groups = REPORTS["kinodynamic"][1]
    _sweep(tmp_path / "sweep", groups)
    out = tmp_path / "out"
    _stored("kinodynamic", groups, out)
    calls = []
    fresh = [{"mode": "none", "seeds": 2, "episodes_per_seed": 256, "success_rate": 0.5, "success_ci95_low": 0.4,
              "success_ci95_high": 0.6}]

    def evaluate(runs, s, overrides=None):
        calls.append(sorted(runs))
        return [{"mode": "none", "seed": 0, "success_rate": 0.5}], fresh

    monkeypatch.setattr(kinodynamic, "final_evaluation", evaluate)
    s = load_config("kinodynamic", "medium", skip_train=True, final_eval=True, sweep_dir=str(tmp_path / "sweep"),
                    results_dir=str(out))
    result = kinodynamic.run(s, tmp_path)
    assert calls == [sorted(groups)]
    assert result["final_evaluation"] == fresh
    assert "0.5" in (out / "kinodynamic_final_eval.csv").read_text()


@pytest.mark.parametrize("bad, match", [({"final_eval": "yes"}, "final_eval must be true, false or null"),
                                        ({"final_eval": True, "final_eval_episodes": 0}, "final_eval_episodes is 0")])
def test_a_bad_final_eval_is_named_before_anything_runs(bad, match, tmp_path, no_evaluation, monkeypatch):
    monkeypatch.setattr(kinodynamic, "launch_sweep", _forbid)
    s = load_config("kinodynamic", "medium", sweep_dir=str(tmp_path / "nothing"), results_dir=str(tmp_path), **bad)
    with pytest.raises(ValueError, match=match):
        kinodynamic.run(s, tmp_path)  # without skip_train: it would launch the sweep next


@pytest.mark.parametrize("name", sorted(REPORTS))
def test_final_eval_is_a_setting_of_each_report(name):
    from hydra import compose, initialize_config_dir

    from erl.experiments.common import CONF_DIR, settings

    assert load_config(name, "medium")["final_eval"] is None
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose(config_name=name, overrides=["size=medium", "skip_train=true", "final_eval=true"])
    assert fe.wants_final_evaluation(settings(cfg)) is True


def test_final_eval_defaults_to_after_training_only():
    assert fe.wants_final_evaluation({"skip_train": False}) is True
    assert fe.wants_final_evaluation({"skip_train": True}) is False
    assert fe.wants_final_evaluation({"skip_train": True, "final_eval": True, "final_eval_episodes": 8}) is True
    assert fe.wants_final_evaluation({"skip_train": False, "final_eval": False}) is False
