"""erl.evaluate: a run's checkpoint evaluated again gives the run's own last evaluation (one plan per
episode, the same contexts), overrides change the task, the Wilson interval is scipy's, and bad
input fails with what is allowed."""

import json

import pytest
import torch
from scipy.stats import binomtest

from erl.evaluate import apply_overrides, evaluate_run, group_differences, main, wilson_interval
from erl.logging import read_mcap, read_rrd
from erl.logging.rerun_logger import rollout_path
from short_runs import train_via_point

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("evaluate_run")
    rows = train_via_point(run_dir, "algo=bbrl", "mp=bmp", "iterations=3", "eval_every=3", "num_eval=16")
    return run_dir, rows


@pytest.mark.parametrize("k,n", [(0, 10), (3, 10), (10, 10), (117, 256)])
def test_wilson_interval_is_scipys(k, n):
    ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    assert wilson_interval(k, n) == pytest.approx((ci.low, ci.high), abs=1e-6)


def test_the_checkpoint_gives_the_runs_last_evaluation(run, tmp_path):
    run_dir, rows = run
    report = evaluate_run(run_dir, episodes=16)
    assert report["iteration"] == 3 and report["episodes"] == 16
    assert report["eval/success_rate"] == pytest.approx(rows[-1]["eval/success_rate"], abs=0)
    assert report["eval/return"] == pytest.approx(rows[-1]["eval/return"], rel=1e-6)
    assert report["eval/via_error"] == pytest.approx(rows[-1]["eval/via_error"], rel=1e-6)
    assert report["successes"] == round(16 * report["eval/success_rate"])
    # more episodes start with the same 16 contexts; other contexts give other returns
    more = evaluate_run(run_dir, episodes=64)
    other = evaluate_run(run_dir, episodes=16, seed_offset=1)
    assert more["episodes"] == 64 and other["eval/return"] != pytest.approx(report["eval/return"], rel=1e-6)


def test_overrides_change_the_task(run):
    run_dir, _ = run
    base = evaluate_run(run_dir, episodes=32)
    loose = evaluate_run(run_dir, episodes=32, overrides=["task.via_tol=10.0", "task.stop_tol=100"])
    assert loose["eval/success_rate"] == 1.0  # every episode within 10 m and 100 m/s
    assert loose["eval/return"] == pytest.approx(base["eval/return"], rel=1e-6)  # the reward does not read them
    assert loose["overrides"] == ["task.via_tol=10.0", "task.stop_tol=100"]


def test_cli_writes_the_report_and_the_episodes(run, tmp_path, capsys):
    run_dir, _ = run
    out, rrd, mcap = tmp_path / "report.json", tmp_path / "eval.rrd", tmp_path / "eval.mcap"
    assert main([str(run_dir), "-n", "8", "--json", str(out), "--rrd", str(rrd), "--mcap", str(mcap),
                 "--log-episodes", "2"]) == 0
    logged = read_mcap(mcap).episodes
    assert [(e.iteration, e.episode) for e in logged] == [(3, 0), (3, 1)] and logged[0].data["pos"].shape == (101, 2)
    report = json.loads(out.read_text())
    assert report["episodes"] == 8 and 0.0 <= report["eval/success_rate_ci95"][0] <= report["eval/success_rate_ci95"][1]
    assert "success" in capsys.readouterr().out
    paths = read_rrd(rrd).entity_paths
    assert {rollout_path(3, 0), rollout_path(3, 1)} <= paths and rollout_path(3, 2) not in paths


def test_bad_input_names_what_is_allowed(run, tmp_path, capsys):
    run_dir, _ = run
    with pytest.raises(ValueError, match=r"no key 'task.via_tolerance'.*allowed there: \[.*'via_tol'"):
        apply_overrides({"task": {"via_tol": 0.05}}, ["task.via_tolerance=1"])
    with pytest.raises(ValueError, match="key=value"):
        apply_overrides({"task": {}}, ["task.via_tol"])
    with pytest.raises(ValueError, match="positive integer"):
        evaluate_run(run_dir, episodes=0)
    with pytest.raises(FileNotFoundError, match="checkpoint.pt does not exist"):
        evaluate_run(tmp_path)
    assert main([str(run_dir), "--set", "algo.nope=1"]) == 2
    assert "algo.nope" in capsys.readouterr().err
    assert apply_overrides({"a": {"b": 1}}, ["a.b=[1, 2]", "a.b=null"]) == {"a": {"b": None}}


def test_a_replanning_run_is_evaluated_as_it_trained(tmp_path):
    """Its episodes re-plan (four decisions of 25 steps), report the task's per-episode values, and
    give the run's last logged evaluation back: the checkpoint's normaliser, which holds the last
    iteration's decision inputs, is the one the logged evaluation used."""
    run_dir = tmp_path / "replan"
    rows = train_via_point(run_dir, "algo=bbrl", "mp=bmp", "iterations=2", "eval_every=2", "num_eval=8",
                           "algo.replan_every=25")
    report = evaluate_run(run_dir, episodes=8, rrd=tmp_path / "replan.rrd", log_episodes=1)
    assert 0.0 <= report["eval/success_rate"] <= 1.0 and report["eval/via_error"] > 0
    assert report["eval/success_rate"] == rows[-1]["eval/success_rate"]
    assert report["eval/return"] == pytest.approx(rows[-1]["eval/return"], rel=1e-6)
    assert report["eval/via_error"] == pytest.approx(rows[-1]["eval/via_error"], rel=1e-6)
    rec = read_rrd(tmp_path / "replan.rrd")
    assert f"{rollout_path(2, 0)}/joints/vel/q0/replan" in rec.entity_paths  # the replanning points are marked


def test_the_mean_policys_share_beyond_the_limits(tmp_path):
    """With joint limits the report holds the share of episodes beyond them; hard mode's is 0."""
    for mode in ("none", "hard"):
        run_dir = tmp_path / mode
        train_via_point(run_dir, "algo=bbrl", "mp=bmp", "iterations=2", "eval_every=0", "algo.max_vel=[0.3]",
                        f"algo.kinodynamic={mode}", "algo.policy.init_std=2.0")
        report = evaluate_run(run_dir, episodes=16)
        assert 0.0 <= report["eval/vel_violation_rate"] <= 1.0
        if mode == "hard":
            assert report["eval/vel_violation_rate"] == 0.0


def test_group_differences_closed_form():
    """Two seeds (0, 1) against two (0, 0): resample means 0, 0.5, 1 with probabilities 1/4, 1/2, 1/4 minus 0."""
    reports = [{"run_dir": f"sweep/{g}/seed_{k}", "eval/success_rate": v}
               for g, k, v in (("a", 0, 0.0), ("a", 1, 1.0), ("b", 0, 0.0), ("b", 1, 0.0), ("c", 0, 0.25))]
    rows = group_differences(reports)
    assert [(r["group"], r["minus"]) for r in rows] == [("a", "b"), ("a", "c"), ("b", "c")]
    assert (rows[0]["success_difference"], rows[0]["ci95_low"], rows[0]["ci95_high"]) == pytest.approx((0.5, 0.0, 1.0))
    assert rows[1]["runs"] == 2 and rows[1]["runs_minus"] == 1 and rows[2]["success_difference"] == pytest.approx(-0.25)


def test_overrides_may_set_a_constructor_argument_the_run_did_not_write():
    """A run made before a task gained an option is evaluated with it (box pushing's `change`)."""
    old = {"task": {"_target_": "tasks.box_pushing.BoxPushingEnv", "reward": "dense"}}
    assert apply_overrides(old, ["task.change=mass"])["task"] == {**old["task"], "change": "mass"}
    with pytest.raises(ValueError, match=r"'task.chnage'.*allowed there: \[.*'change', 'change_factor'"):
        apply_overrides(old, ["task.chnage=mass"])


def test_a_sweep_directory_evaluates_every_run_below_it(run, tmp_path, capsys):
    import csv
    import shutil

    run_dir, _ = run
    for group in ("bbrl", "copy"):
        for seed in (0, 1):
            shutil.copytree(run_dir, tmp_path / "sweep" / group / f"seed_{seed}", ignore=shutil.ignore_patterns("eval"))
    (tmp_path / "sweep" / "notes").mkdir()  # no checkpoint: not a run
    assert main([str(tmp_path / "sweep"), "-n", "8"]) == 0
    reports = json.loads((tmp_path / "sweep" / "eval" / "eval.json").read_text())
    assert [r["run_dir"].split("sweep/")[1] for r in reports] == ["bbrl/seed_0", "bbrl/seed_1", "copy/seed_0",
                                                                 "copy/seed_1"]
    with open(tmp_path / "sweep" / "eval" / "eval.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 4 and float(rows[0]["eval/success_rate"]) == reports[0]["eval/success_rate"]
    with open(tmp_path / "sweep" / "eval" / "eval_groups.csv") as f:
        group, _ = list(csv.DictReader(f))  # the seeds of a directory are runs of one configuration
    assert group["group"] == "bbrl" and group["runs"] == "2"
    assert float(group["success_rate"]) == pytest.approx(sum(r["eval/success_rate"] for r in reports[:2]) / 2)
    with open(tmp_path / "sweep" / "eval" / "eval_differences.csv") as f:
        (pair,) = list(csv.DictReader(f))  # the same checkpoints: no difference, and no spread of it
    assert (pair["group"], pair["minus"]) == ("bbrl", "copy")
    assert float(pair["success_difference"]) == float(pair["ci95_low"]) == float(pair["ci95_high"]) == 0.0
    assert "bbrl minus copy: success +0.000" in capsys.readouterr().out
    # two runs at once, in processes: the same reports
    assert main([str(tmp_path / "sweep"), "-n", "8", "--jobs", "2", "--json", str(tmp_path / "par.json")]) == 0
    assert json.loads((tmp_path / "par.json").read_text()) == reports
    assert main([str(tmp_path / "sweep"), "--jobs", "0"]) == 2 and "--jobs must be at least 1" in capsys.readouterr().err
    assert main([str(tmp_path / "sweep"), "--rrd", str(tmp_path / "x.rrd")]) == 2
    assert "write one run's episodes" in capsys.readouterr().err
    assert main([str(tmp_path / "sweep" / "notes")]) == 2


def test_the_checkpoint_file_itself_names_its_run(run):
    run_dir, rows = run
    report = evaluate_run(run_dir / "checkpoint.pt", episodes=16)
    assert report["eval/success_rate"] == pytest.approx(rows[-1]["eval/success_rate"], abs=0)


def test_a_bad_checkpoint_is_named_with_advice_for_evaluation(tmp_path):
    from erl.run.checkpoint import CheckpointError

    (tmp_path / "checkpoint.pt").write_text("not a checkpoint\n")
    with pytest.raises(CheckpointError) as err:
        evaluate_run(tmp_path, episodes=2)
    text = str(err.value)
    assert str(tmp_path / "checkpoint.pt") in text and "resume=false" not in text and "evaluate another run" in text
