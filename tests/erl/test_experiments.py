"""The BMP-paper experiments at their short size: the claims' direction, not fixed numbers.

Each experiment's ``run(settings, out_dir)`` is called directly (no Hydra app, no training
subprocess); settings come from ``conf/experiments/<name>.yaml`` via ``load_config``.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from erl.experiments import box_pushing, constant_segments, imitation, planning, regression
from erl.experiments.common import load_config, settings
from erl.experiments.digits import make_digits


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)  # the experiments' batches are small; 1 thread avoids oversubscription
    yield
    torch.set_num_threads(n)


# ---------------------------------------------------------------------- digits
def test_digits_deterministic_at_rest_and_images_in_range():
    a = make_digits(12, seed=3, image=True)
    b = make_digits(12, seed=3, image=True)
    c = make_digits(12, seed=4)
    for key in ("pos", "vel", "labels", "images"):
        np.testing.assert_array_equal(a[key], b[key])
    assert not np.allclose(a["pos"], c["pos"])
    assert a["pos"].shape == (12, 301, 2) and a["times"][-1] == pytest.approx(3.0)
    np.testing.assert_array_equal(a["vel"][:, 0], 0.0)  # starts at rest
    # the analytic velocity is the derivative of the position (central differences)
    dt = a["times"][1] - a["times"][0]
    fd = (a["pos"][:, 2:] - a["pos"][:, :-2]) / (2 * dt)
    assert np.abs(fd - a["vel"][:, 1:-1]).max() < 0.05 * np.abs(a["vel"]).max()
    assert a["images"].shape == (12, 28, 28)
    assert a["images"].min() >= 0.0 and a["images"].max() <= 1.0 and a["images"].max() > 0.9


def test_settings_flatten_sizes():
    cfg = {"size": "full", "a": 1, "sizes": {"short": {"n": 1}, "full": {"n": 2}}, "hydra": {}}
    assert settings(cfg) == {"size": "full", "a": 1, "n": 2}
    with pytest.raises(ValueError, match="size must be one of"):
        settings({"size": "huge", "sizes": {"short": {}}})


# ---------------------------------------------------------------------- claim 1
def test_regression_bmp_below_prodmp(tmp_path):
    out = regression.run(load_config("regression", "short"), tmp_path)
    i = out["num_weights"].index(8)
    assert out["mse"]["bmp"][i] < out["mse"]["prodmp"][i]
    assert out["mse"]["bmp"][i] < out["mse"]["promp"][i]
    assert out["mse"]["bmp"][0] > out["mse"]["bmp"][-1]  # more weights, lower error
    assert (tmp_path / "regression.png").exists() and (tmp_path / "regression.csv").exists()


# ---------------------------------------------------------------------- claim 2
def test_constant_segments_bmp_exact_prodmp_not(tmp_path):
    out = constant_segments.run(load_config("constant_segments", "short"), tmp_path)
    assert out["knots_aligned"]
    assert out["max_dev"]["bmp"] < 1e-3
    assert out["max_dev"]["prodmp"] > 1e-3
    assert out["num_weights"]["bmp"] == out["num_weights"]["prodmp"]


# ---------------------------------------------------------------------- claim 3
def test_planning_bmp_boundary_conditions_exact_and_velocity_bound(tmp_path):
    s = load_config("planning", "short")
    out = planning.run(s, tmp_path)
    bmp = out["bmp"]
    for key in ("init_pos_error", "init_vel_error", "final_pos_error", "final_vel_error"):
        assert bmp[key] < 1e-6, key
    # soft penalty: control points within the bound up to 2 % of it, so the path is too (convex hull)
    tol = 0.02 * s["max_vel"]
    assert bmp["vel_cp_excess"] <= tol
    assert bmp["max_abs_vel"] <= bmp["max_abs_vel_cp"] + 1e-9
    assert bmp["max_vel_excess"] <= tol
    # ProDMP only approaches the goal through reward shaping
    assert out["prodmp"]["final_pos_error"] + out["prodmp"]["final_vel_error"] > 1e-6
    assert (tmp_path / "planning.png").exists()


# ---------------------------------------------------------------------- claim 4
@pytest.mark.long
def test_imitation_all_mps_train(tmp_path):
    # the short size cut to 3 epochs and no time budget: the same work however busy the machine is
    s = load_config("imitation", "short", epochs=3, time_budget_s=None)
    out = imitation.run(s, tmp_path)
    for name in ("bmp", "promp", "prodmp"):
        r = out[name]
        assert len(r["train_nll"]) >= 2
        assert np.isfinite(r["train_nll"]).all() and np.isfinite(r["test_nll_final"])
        assert r["train_nll"][-1] < r["train_nll"][0], name
        assert np.isfinite(r["test_mse"])
    assert (tmp_path / "imitation.png").exists()


# ---------------------------------------------------------------------- claim 5 (profiles only)
def test_box_pushing_velocity_profiles(tmp_path):
    s = load_config("box_pushing", "short", profiles_only=True, profile_source="prior")
    profiles = box_pushing.velocity_profiles(s)
    bmp, prodmp = profiles["bmp"]["vel"], profiles["prodmp"]["vel"]
    assert bmp[0] == 0.0 and abs(bmp[-1]) < 1e-12  # exact boundary conditions
    assert np.abs(bmp).max() > 0.1  # and it does move
    assert prodmp[0] == pytest.approx(0.0, abs=1e-12)
    assert abs(prodmp[-1]) > 1e-3  # ProDMP does not end at rest
    out = box_pushing.run(s, tmp_path)
    assert "NOT TRAINED" in out["profiles"]["bmp"]["source"]
    assert (tmp_path / "box_pushing_joint_velocity.png").exists()


def test_box_pushing_sweep_command():
    s = load_config("box_pushing", "short")
    tmp = Path("/tmp/sweep")
    cmd = box_pushing.sweep_command(s, tmp)
    joined = " ".join(cmd)
    for part in ("-m erl.train -m", "mp=bmp,prodmp", "algo=bbrl,tce", "seed=0,1,2,3", "task=box_pushing_dense",
                 f"hydra.sweep.dir={tmp}", "iterations="):
        assert part in joined


def test_box_pushing_fails_clearly_without_trainer(monkeypatch, tmp_path):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "erl.train" else real(name, *a))
    with pytest.raises(RuntimeError, match=r"needs \['erl.train'\]"):
        box_pushing.run(load_config("box_pushing", "short"), tmp_path)


@pytest.mark.parametrize("name", ["regression", "constant_segments", "planning", "imitation", "box_pushing"])
@pytest.mark.parametrize("size", ["short", "full"])
def test_experiment_configs_compose(name, size):
    from hydra import compose, initialize_config_dir

    from erl.experiments.common import CONF_DIR

    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose(config_name=name, overrides=[f"size={size}"], return_hydra_config=True)
    assert cfg.hydra.run.dir == f"logs/experiments/{name}/{size}"
    flat = settings(cfg)
    assert flat["size"] == size and "sizes" not in flat


# ---------------------------------------------------------------------- kinodynamic modes (issue 13)
def test_kinodynamic_sweep_command_puts_each_mode_in_its_own_directory():
    from erl.experiments import kinodynamic

    cmd = " ".join(kinodynamic.sweep_command(load_config("kinodynamic", "medium"), Path("/tmp/k")))
    for part in ("-m erl.train -m", "seed=0,1,2,3", "algo.kinodynamic=none,penalty,hard", "algo=tce", "mp=bmp",
                 "task=box_pushing_dense", "iterations=329", "hydra.sweep.subdir=${algo.kinodynamic}/seed_${seed}",
                 "budget=full", "hydra/launcher=local"):
        assert part in cmd, part


@pytest.mark.parametrize("size", ["short", "medium"])
def test_kinodynamic_config_composes(size):
    from hydra import compose, initialize_config_dir

    from erl.experiments.common import CONF_DIR

    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose(config_name="kinodynamic", overrides=[f"size={size}"], return_hydra_config=True)
    assert settings(cfg)["modes"] == ["none", "penalty", "hard"]


def test_kinodynamic_replot_from_metrics(tmp_path):
    """skip_train=true: curves and the per-mode table from the runs' metrics.csv (written here)."""
    from erl.experiments import kinodynamic
    from erl.run.metrics import MetricsLogger

    rng = np.random.default_rng(0)
    written = {}
    for mode in ("none", "penalty", "hard"):
        for seed in (0, 1):
            run_dir = tmp_path / "sweep" / mode / f"seed_{seed}"
            logger = MetricsLogger(run_dir)
            shares = [0.0] * 5 if mode == "hard" else list(rng.uniform(0.2, 1.0, 5))
            written[(mode, seed)] = shares
            for it, share in enumerate(shares):
                logger.log_metrics({"train/interactions": 1000 * (it + 1), "train/vel_violation_rate": share,
                                    "train/success_rate": 0.1 * it}, step=it)
            logger.flush()
    s = load_config("kinodynamic", "short", skip_train=True, sweep_dir=str(tmp_path / "sweep"))
    out = kinodynamic.run(s, tmp_path / "out")
    table = {row["mode"]: row for row in out["table"]}
    assert table["hard"]["max_violation_share"] == 0.0
    for mode in ("none", "penalty"):
        values = written[(mode, 0)] + written[(mode, 1)]
        assert table[mode]["max_violation_share"] == pytest.approx(max(values))
        assert table[mode]["mean_violation_share"] == pytest.approx(sum(values) / len(values))
    assert table["none"]["final_success"] == pytest.approx(0.4)
    for name in ("kinodynamic.png", "kinodynamic_curves.csv", "kinodynamic_table.csv", "kinodynamic.json"):
        assert (tmp_path / "out" / name).exists()


# ---------------------------------------------------------------------- replanning vs one-shot (issue 13)
def test_replanning_sweep_command_puts_each_mode_in_its_own_directory():
    from erl.experiments import replanning

    cmd = " ".join(replanning.sweep_command(load_config("replanning", "medium"), Path("/tmp/r")))
    for part in ("-m erl.train -m", "seed=0,1,2,3", "algo.replan_every=null,25", "algo=tce", "mp=bmp",
                 "task=box_pushing_friction_change", "iterations=329",
                 "hydra.sweep.subdir=replan_${algo.replan_every}/seed_${seed}", "budget=full", "hydra/launcher=local"):
        assert part in cmd, part


def test_replanning_replot_from_metrics_and_measure_continuity(tmp_path):
    """skip_train=true: curves and the table from the runs' metrics.csv (written here), and the
    continuity measured on box pushing with the friction change: 0 to 1e-9 for BMP and ProDMP."""
    from erl.experiments import replanning
    from erl.run.metrics import MetricsLogger

    for mode, final in (("replan_None", 0.3), ("replan_25", 0.6)):
        for seed in (0, 1):
            logger = MetricsLogger(tmp_path / "sweep" / mode / f"seed_{seed}")
            for it in range(4):
                logger.log_metrics({"train/interactions": 1000 * (it + 1), "train/success_rate": final * it / 3},
                                   step=it)
            logger.flush()
    s = load_config("replanning", "short", skip_train=True, sweep_dir=str(tmp_path / "sweep"))
    out = replanning.run(s, tmp_path / "out")
    table = {row["mode"]: row for row in out["table"]}
    assert table["replan_None"]["final_success"] == pytest.approx(0.3)
    assert table["replan_25"]["final_success"] == pytest.approx(0.6)
    gaps = out["continuity"]
    assert {(g["mp"], g["condition_on"]) for g in gaps} == {(m, c) for m in ("bmp", "prodmp")
                                                             for c in ("measured", "desired")}
    assert all(g["max_pos_gap"] < 1e-9 and g["max_vel_gap"] < 1e-9 and g["dtype"] == "float64" for g in gaps)
    for name in ("replanning.png", "replanning_curves.csv", "replanning_table.csv", "replanning_continuity.csv",
                 "replanning.json"):
        assert (tmp_path / "out" / name).exists()


def test_replanning_report_holds_evaluation_and_training_success_and_can_skip_unfinished_runs(tmp_path):
    """size=medium's report: the evaluation success is the headline, the training success stands
    beside it (table and curves); finished_only=true drops a seed that has not reached `iterations`."""
    import csv

    from erl.experiments import replanning
    from erl.run.metrics import MetricsLogger

    finals = {("replan_None", 0): (0.4, 0.1), ("replan_None", 1): (0.6, 0.3), ("replan_25", 0): (0.5, 0.5)}
    for (mode, seed), (eval_final, train_final) in finals.items():
        logger = MetricsLogger(tmp_path / "sweep" / mode / f"seed_{seed}")
        for it in range(4):
            logger.log_metrics({"train/interactions": 1000 * (it + 1), "train/success_rate": train_final * it / 3,
                                "eval/success_rate": eval_final * it / 3}, step=it)
        logger.flush()
    unfinished = MetricsLogger(tmp_path / "sweep" / "replan_25" / "seed_1")  # 2 of 4 iterations so far
    for it in range(2):
        unfinished.log_metrics({"train/interactions": 1000 * (it + 1), "train/success_rate": 0.9,
                                "eval/success_rate": 0.9}, step=it)
    unfinished.flush()
    common = dict(skip_train=True, sweep_dir=str(tmp_path / "sweep"), success_column="eval/success_rate",
                  continuity_mps=[], iterations=4)
    out = replanning.run(load_config("replanning", "short", finished_only=True, **common), tmp_path / "out")
    table = {row["mode"]: row for row in out["table"]}
    assert table["replan_None"]["seeds"] == 2 and table["replan_25"]["seeds"] == 1
    assert table["replan_None"]["final_success"] == pytest.approx(0.5)  # mean of 0.4 and 0.6
    assert table["replan_None"]["train_final_success"] == pytest.approx(0.2)
    assert table["replan_25"]["final_success"] == pytest.approx(0.5)
    assert table["replan_25"]["train_final_success"] == pytest.approx(0.5)
    with open(tmp_path / "out" / "replanning_curves.csv") as f:
        metrics = {row["metric"] for row in csv.DictReader(f)}
    assert metrics == {"eval/success_rate", "train/success_rate"}
    # without finished_only the unfinished seed counts, on the interactions both seeds reached
    out = replanning.run(load_config("replanning", "short", **common), tmp_path / "all")
    table = {row["mode"]: row for row in out["table"]}
    assert table["replan_25"]["seeds"] == 2


@pytest.mark.long
def test_replanning_final_evaluation_of_the_finished_checkpoints(tmp_path):
    """Each finished run's checkpoint evaluated again on final_eval_episodes contexts; a mode's row is
    the mean over its seeds; a run whose checkpoint is short of `iterations` is left out."""
    from erl.evaluate import evaluate_run
    from erl.experiments.final_evaluation import final_evaluation
    from erl.experiments.kinodynamic import find_runs
    from short_runs import train_via_point

    sweep = tmp_path / "sweep"
    for mode, seed, iterations, extra in (("replan_None", 0, 2, []), ("replan_None", 1, 2, []),
                                          ("replan_25", 0, 2, ["algo.replan_every=25"]),
                                          ("replan_25", 1, 1, ["algo.replan_every=25"])):
        train_via_point(sweep / mode / f"seed_{seed}", "algo=bbrl", "mp=bmp", f"iterations={iterations}",
                        "eval_every=0", f"seed={seed}", *extra)
    s = load_config("replanning", "short", iterations=2, final_eval_episodes=8,
                    final_eval_variants={"loose": ["task.via_tol=10.0", "task.stop_tol=100"]})
    per_seed, per_mode = final_evaluation(find_runs(sweep, ["replan_None", "replan_25"]), s)
    assert [(r["mode"], r["seed"]) for r in per_seed] == [("replan_25", 0), ("replan_None", 0), ("replan_None", 1)]
    modes = {r["mode"]: r for r in per_mode}
    assert modes["replan_25"]["seeds"] == 1 and modes["replan_None"]["seeds"] == 2
    direct = [evaluate_run(sweep / "replan_None" / f"seed_{k}", episodes=8)["eval/success_rate"] for k in (0, 1)]
    assert modes["replan_None"]["success_rate"] == pytest.approx(sum(direct) / 2)
    assert modes["replan_None"]["success_ci95_low"] <= modes["replan_None"]["success_rate"] <= \
        modes["replan_None"]["success_ci95_high"]
    assert "via_error" not in modes["replan_None"] and "return" in modes["replan_None"]
    # the variant: every episode succeeds within 10 m and 100 m/s
    assert all(r["success_rate_loose"] == 1.0 for r in per_seed) and modes["replan_25"]["success_rate_loose"] == 1.0
    assert modes["replan_None"]["success_loose_ci95_low"] == 1.0
    # two evaluations at once, in processes: the same rows (computed again: the stored ones removed)
    for stored in sweep.glob("*/seed_*/final_eval"):
        shutil.rmtree(stored)
    assert final_evaluation(find_runs(sweep, ["replan_None", "replan_25"]), {**s, "final_eval_jobs": 2}) == (per_seed,
                                                                                                        per_mode)
    # a baseline evaluated on a changed task throughout (final_eval_baselines' overrides)
    rows, (base,) = final_evaluation({"baseline": {0: sweep / "replan_None" / "seed_0"}},
                                     {**s, "final_eval_variants": {}}, {"baseline": ["task.via_tol=10.0",
                                                                                     "task.stop_tol=100"]})
    assert base["mode"] == "baseline" and base["success_rate"] == 1.0 and "success_rate_loose" not in base
    for bad, match in (({"final_eval_episodes": -1}, "integer >= 0"),
                       ({"final_eval_variants": {"loose": "task.via_tol=10"}}, "list of key=value"),
                       ({"final_eval_jobs": 0}, "final_eval_jobs must be an integer >= 1")):
        with pytest.raises(ValueError, match=match):
            final_evaluation({}, {**s, **bad})


def test_replanning_figure_draws_the_final_evaluation_and_a_baseline(tmp_path):
    from erl.experiments import replanning
    from erl.run.curves import summarize

    x = np.array([1000.0, 2000.0])
    curves = {"eval/success_rate": {m: summarize({0: (x, np.array([0.1, v])), 1: (x, np.array([0.2, v]))})
                                    for m, v in (("replan_25", 0.6), ("replan_None", 0.5))}}
    final = [{"mode": m, "seeds": 2, "episodes_per_seed": 8, "success_rate": v, "success_ci95_low": v - 0.05,
              "success_ci95_high": v + 0.05} for m, v in (("replan_25", 0.62), ("replan_None", 0.5),
                                                         ("trained_without_change", 0.55))]
    s = load_config("replanning", "short")
    path = replanning.plot(curves, tmp_path / "r.png", s, final)
    assert path.exists() and path.stat().st_size > 1000


def test_final_evaluation_differences_between_modes():
    """Each earlier mode minus each later one, over their seeds' success rates, with the two-sample
    bootstrap interval (here the closed form: (0, 1) vs (0, 0) spans [0, 1]); a mode without seeds is left out."""
    from erl.experiments.final_evaluation import differences

    per_seed = [{"mode": "replan_25", "seed": 0, "success_rate": 0.0}, {"mode": "replan_25", "seed": 1, "success_rate": 1.0},
                {"mode": "replan_None", "seed": 0, "success_rate": 0.0}, {"mode": "replan_None", "seed": 1, "success_rate": 0.0},
                {"mode": "baseline", "seed": 0, "success_rate": 0.25}]
    rows = differences(per_seed, ["replan_25", "replan_None", "baseline", "not_run"])
    assert [(r["mode"], r["minus"]) for r in rows] == [("replan_25", "replan_None"), ("replan_25", "baseline"),
                                                       ("replan_None", "baseline")]
    assert (rows[0]["difference"], rows[0]["ci95_low"], rows[0]["ci95_high"]) == pytest.approx((0.5, 0.0, 1.0))
    assert rows[2]["difference"] == pytest.approx(-0.25) and rows[2]["ci95_low"] == rows[2]["ci95_high"] == pytest.approx(-0.25)
    assert rows[1]["seeds"] == 2 and rows[1]["seeds_minus"] == 1
