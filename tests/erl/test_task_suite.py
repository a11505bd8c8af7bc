"""The task-suite experiment (conf/experiments/task_suite.yaml): its per-task settings, budgets,
sweep commands and the report redrawn from metrics written here (no training)."""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from erl.experiments import box_pushing, task_suite
from erl.experiments.common import compose_train_config, load_config


def _tasks(size: str, **overrides) -> dict:
    if size == "medium" and not overrides:
        return _medium()
    return task_suite.task_settings(load_config("task_suite", size, sweep_root="/tmp/suite", **overrides))


@functools.lru_cache(maxsize=1)
def _medium() -> dict:  # composing the trainer's config per task is the slow part: once per worker
    return task_suite.task_settings(load_config("task_suite", "medium", sweep_root="/tmp/suite"))


def test_medium_runs_every_task_at_two_million_interactions():
    tasks = _tasks("medium")
    assert list(tasks) == ["reach", "push", "pick_place", "door_open", "button_press", "reach_uniform_goals", "hopper_jump",
                           "hopper_jump_observation", "hopper_jump_bmp_hold", "hopper_jump_bmp_fine",
                           "hopper_jump_reference_schedules"]
    # TCE_RL's batches (conf/specialize/tce_reference_*.yaml): Meta-World 16 envs x 1 episode of 400
    # steps, hopper jump 32 envs x 2 episodes of 250 steps; the fewest iterations reaching 2 M
    hopper = ("hopper_jump", "hopper_jump_observation", "hopper_jump_bmp_hold", "hopper_jump_bmp_fine",
              "hopper_jump_reference_schedules")
    assert {n: t["iterations"] for n, t in tasks.items()} == {**{n: 313 for n in tasks if n not in hopper},
                                                             **{n: 125 for n in hopper}}
    assert 313 * 16 * 400 >= 2e6 > 312 * 16 * 400 and 125 * 64 * 250 == 2e6
    # two runs at once on two cores: the hopper's physics threads (else one per core) held to one per run
    assert all("task.num_threads=1" in tasks[n]["overrides"] for n in hopper)
    for name, t in tasks.items():
        assert t["sweep_dir"] == f"/tmp/suite/{name}/runs" and t["seeds"] == [0, 1]
        assert t["overrides"][:1] == ["budget=full"]  # the suite's first, then the task's own


def test_hopper_arm_is_the_papers_sparse_task_and_the_dense_one_runs_when_named():
    """TCE_RL's and TOP-ERL's hopper configs train on fancy_ProDMP_TCE/HopperJumpSparse-v0: the suite's
    hopper arm is task=hopper_jump_sparse; the dense HopperJump-v0 is an extra arm, left out of medium."""
    hop = _tasks("medium")["hopper_jump"]
    assert hop["task"] == "hopper_jump_sparse" and hop["metric"] == "max_height"
    cmd = " ".join(box_pushing.sweep_command(hop, Path(hop["sweep_dir"])))
    for part in ("task=hopper_jump_sparse", "mp=bmp_hopper,prodmp_hopper_reference", "iterations=125"):
        assert part in cmd, part
    # tce_reference's hopper values reach the sparse task too (conf/specialize/tce_reference_hopper_jump_sparse.yaml)
    algo = compose_train_config(["algo=tce_reference", "task=hopper_jump_sparse", *hop["overrides"]]).algo
    assert (algo.num_envs, algo.episodes_per_env, algo.cov_bound, algo.policy_lr) == (32, 2, 0.02, 1e-4)
    # TCE_RL's 25 points num_all // num_select = 250 // 25 steps apart (select_ctx_pred_pts, fixed_interval):
    # every draw reaches the last 10 steps, where the sparse reward is
    assert (algo.loss.num_points, algo.loss.interval) == (25, 250 // 25)
    from erl.algos.tce import segment_times

    for seed in range(20):
        times = segment_times(250, algo.loss.num_points, algo.loss.interval, torch.Generator().manual_seed(seed))
        assert times[0] >= 1 and times[-1] > 240, times
    dense = _tasks("medium", only=["hopper_jump_dense"])
    assert list(dense) == ["hopper_jump_dense"]
    assert dense["hopper_jump_dense"]["task"] == "hopper_jump" and dense["hopper_jump_dense"]["iterations"] == 125
    assert dense["hopper_jump_dense"]["sweep_dir"] == "/tmp/suite/hopper_jump_dense/runs"


def test_the_input_arm_gives_the_policy_tce_rls_input():
    """The sensitivity arm hopper_jump_observation: the sparse hopper and the reference's ProDMP with the
    policy reading the whole reset observation, unnormalised, as TCE_RL's does."""
    from hydra.utils import instantiate

    from erl.run.setup import build

    arm = _tasks("medium")["hopper_jump_observation"]
    assert arm["task"] == "hopper_jump_sparse" and arm["mps"] == ["prodmp_hopper_reference"]
    cfg = compose_train_config(["algo=tce_reference", f"task={arm['task']}", f"mp={arm['mps'][0]}",
                                *arm["overrides"], "algo.num_envs=2", "algo.episodes_per_env=1", "num_eval=0"])
    net = build(cfg).policy.module
    assert net.context_dim == 16 and not net.norm.enabled
    env = instantiate(cfg.task, batch_size=[2], seed=0)
    td = env.reset()
    assert torch.equal(td["context"], td["observation"])


@pytest.mark.parametrize("name", ["reach", "hopper_jump"])
def test_num_steps_is_the_tasks_own(name):
    from hydra.utils import instantiate

    t = _tasks("medium")[name]
    cfg = compose_train_config([f"task={t['task']}", *[o for o in t["overrides"] if o.startswith("task.")]])
    env = instantiate(cfg.task, batch_size=[1], seed=0)
    assert env.num_steps == t["num_steps"]


def test_sweep_command_of_a_metaworld_task():
    t = _tasks("medium")["push"]
    cmd = " ".join(box_pushing.sweep_command(t, Path(t["sweep_dir"])))
    for part in ("-m erl.train -m", "seed=0,1", "mp=bmp_metaworld,prodmp_metaworld_reference", "algo=tce_reference",
                 "task=metaworld", "iterations=313", "hydra.sweep.dir=/tmp/suite/push/runs", "task.env_name=push-v3",
                 "hydra/launcher=local", "budget=full"):
        assert part in cmd, part


def test_bmp_configs_learn_the_stated_weights_per_dof():
    """conf/mp/bmp_{metaworld,hopper}.yaml: control points minus the 3 fixed by start pos+vel and end vel."""
    from hydra.utils import instantiate

    for mp, num_dof, learned in (("bmp_metaworld", 4, 9 - 3), ("bmp_hopper", 3, 7 - 3)):
        cfg = compose_train_config([f"mp={mp}"])
        assert instantiate(cfg.mp, num_dof=num_dof, duration=2.0).num_params == num_dof * learned


def test_bad_settings_are_named():
    with pytest.raises(ValueError, match=r"only=\['nope'\].*the tasks are"):
        _tasks("medium", only=["nope"])
    with pytest.raises(ValueError, match="exactly one of iterations and interactions"):
        _tasks("medium", iterations=3)
    with pytest.raises(ValueError, match="interactions must be a positive number"):
        _tasks("medium", interactions=-1.0)
    with pytest.raises(ValueError, match="iterations must be a positive integer"):
        _tasks("short", iterations=0)


def _write_runs(sweep: Path, mps, column: str, finals: dict, seeds=(0, 1), iterations=4):
    from erl.run.metrics import MetricsLogger

    for mp in mps:
        for seed in seeds:
            logger = MetricsLogger(sweep / f"tce_reference_{mp}_task" / f"seed_{seed}")
            for it in range(iterations):
                logger.log_metrics({"train/interactions": 1000 * (it + 1),
                                    column: finals[mp] + seed * 0.1 if it == iterations - 1 else 0.0}, step=it)
            logger.flush()


def test_redraw_from_metrics_and_a_subset_keeps_the_other_tasks(tmp_path):
    root = tmp_path / "suite"
    _write_runs(root / "reach" / "runs", ["bmp_metaworld", "prodmp_metaworld_reference"], "train/success_rate",
                {"bmp_metaworld": 0.5, "prodmp_metaworld_reference": 0.2})
    _write_runs(root / "hopper_jump" / "runs", ["bmp_hopper", "prodmp_hopper_reference"], "train/max_height",
                {"bmp_hopper": 1.7, "prodmp_hopper_reference": 1.6})
    s = load_config("task_suite", "short", skip_train=True, sweep_root=str(root), results_dir=str(tmp_path / "out"),
                    final_eval_episodes=0)
    out = task_suite.run(s, tmp_path / "out")
    groups = out["tasks"]["reach"]["groups"]
    # the mean over seeds of the last rows written above: (x + (x + 0.1)) / 2
    assert groups["tce_reference_bmp_metaworld"]["final"] == pytest.approx(0.55)
    assert groups["tce_reference_prodmp_metaworld_reference"]["final"] == pytest.approx(0.25)
    assert out["tasks"]["hopper_jump"]["groups"]["tce_reference_bmp_hopper"]["final"] == pytest.approx(1.75)
    assert out["tasks"]["hopper_jump"]["metric"] == "train/max_height"
    for name in ("reach/task_suite_reach.png", "reach/task_suite_reach_curves.csv",
                 "hopper_jump/task_suite_hopper_jump.png", "task_suite.csv", "task_suite.json"):
        assert (tmp_path / "out" / name).exists(), name
    from erl.experiments.common import load_table

    rows = {(r["task"], r["mode"]): r for r in load_table(tmp_path / "out" / "task_suite.csv")}
    assert rows[("hopper_jump", "tce_reference_prodmp_hopper_reference")]["curve"] == pytest.approx(1.65)
    assert rows[("reach", "tce_reference_bmp_metaworld")]["interactions"] == 4000
    # a redraw of one task leaves the other's results in task_suite.json as they were
    again = task_suite.run({**s, "only": ["hopper_jump"]}, tmp_path / "out")
    assert set(again["tasks"]) == {"reach", "hopper_jump"}
    stored = json.loads((tmp_path / "out" / "task_suite.json").read_text())
    assert stored["tasks"]["reach"]["groups"]["tce_reference_bmp_metaworld"]["final"] == pytest.approx(0.55)


def test_finished_only_reports_the_tasks_with_a_finished_run_and_keeps_the_others(tmp_path, capsys):
    """A look at a running suite: a task whose runs are all unfinished is said and left as it was, the
    others are redrawn; with no finished run anywhere there is nothing to report, which is said."""
    root = tmp_path / "suite"
    _write_runs(root / "reach" / "runs", ["bmp_metaworld"], "train/success_rate", {"bmp_metaworld": 0.5})
    _write_runs(root / "hopper_jump" / "runs", ["bmp_hopper"], "train/max_height", {"bmp_hopper": 1.7}, iterations=1)
    s = load_config("task_suite", "short", skip_train=True, finished_only=True, sweep_root=str(root),
                    results_dir=str(tmp_path / "out"), final_eval_episodes=0, only=["reach", "hopper_jump"])
    assert _tasks("short")["hopper_jump"]["iterations"] > 1  # so one row is an unfinished run
    out = task_suite.run(s, tmp_path / "out")
    assert set(out["tasks"]) == {"reach"}
    assert "hopper_jump not reported: none of the 2 runs under" in capsys.readouterr().out
    with pytest.raises(box_pushing.NoFinishedRuns, match=r"no task of \['hopper_jump'\] has a finished run yet"):
        task_suite.run({**s, "only": ["hopper_jump"]}, tmp_path / "out")
    stored = json.loads((tmp_path / "out" / "task_suite.json").read_text())
    assert set(stored["tasks"]) == {"reach"}  # the failed redraw wrote nothing
    with pytest.raises(RuntimeError, match="no runs with metrics.csv under"):
        box_pushing.select_runs({}, 4, True, root)


def test_final_evaluation_reports_the_hopper_height_with_its_interval(tmp_path, monkeypatch):
    """The per-mode row of a metric other than success: the mean over seeds with a bootstrap interval
    that holds it (scipy-free check: the seeds' min and max bound the interval)."""
    per_seed = [{"mode": "m", "seed": k, "success_rate": 0.0, "max_height": h} for k, h in enumerate((1.6, 1.8))]
    monkeypatch.setattr(task_suite, "final_evaluation", lambda runs, t: (per_seed, [{"mode": "m", "max_height": 1.7,
                                                                                     "success_rate": 0.0}]))
    root = tmp_path / "suite"
    _write_runs(root / "hopper_jump" / "runs", ["bmp_hopper"], "train/max_height", {"bmp_hopper": 1.7})
    s = load_config("task_suite", "short", skip_train=True, sweep_root=str(root), results_dir=str(tmp_path / "out"),
                    only=["hopper_jump"], final_eval=True, final_eval_episodes=4)
    (row,) = task_suite.run(s, tmp_path / "out")["tasks"]["hopper_jump"]["final_evaluation"]
    assert row["max_height"] == pytest.approx(1.7)
    assert 1.6 <= row["max_height_ci95_low"] <= 1.7 <= row["max_height_ci95_high"] <= 1.8
    assert not math.isnan(row["max_height_ci95_low"]) and np.isfinite(row["max_height_ci95_high"])


def test_published_curves_are_drawn_and_read_at_the_runs_final_interactions(tmp_path):
    """A task's ``published`` entry: each method's line at the runs' last interactions (4000 here),
    linear between the figure's points (a line y = 1 + x / 1e4 gives 1.4 there), and no value where
    the figure hides the line (BBRL's points skip 2000-6000)."""
    csv_path = tmp_path / "published.csv"
    lines = ["panel,method,interactions,value"]
    lines += [f"hopper_jump,TCE,{x},{1 + x / 1e4}" for x in range(0, 10001, 1000)]
    lines += [f"hopper_jump,BBRL,{x},1.5" for x in (0, 1000, 2000, 6000, 7000, 8000, 9000, 10000)]
    lines += ["box_pushing_dense,TCE,0,0.0", "box_pushing_dense,TCE,1000,0.1"]
    csv_path.write_text("\n".join(lines) + "\n")
    root = tmp_path / "suite"
    _write_runs(root / "hopper_jump" / "runs", ["bmp_hopper"], "train/max_height", {"bmp_hopper": 1.7})
    s = load_config("task_suite", "short", skip_train=True, sweep_root=str(root), results_dir=str(tmp_path / "out"),
                    only=["hopper_jump"], final_eval_episodes=0)
    s["tasks"]["hopper_jump"]["published"] = {"csv": str(csv_path), "panel": "hopper_jump", "methods": ["TCE", "BBRL"]}
    pub = task_suite.run(s, tmp_path / "out")["tasks"]["hopper_jump"]["published"]
    assert pub["interactions"] == 4000
    assert pub["values"]["TCE"] == pytest.approx(1.4) and pub["values"]["BBRL"] is None
    from erl.experiments.common import load_table

    (row,) = load_table(tmp_path / "out" / "task_suite.csv")
    assert row["published_TCE"] == pytest.approx(1.4) and "published_BBRL" not in row  # an empty cell
    assert json.loads((tmp_path / "out" / "task_suite.json").read_text())["tasks"]["hopper_jump"]["published"] == pub
    s["tasks"]["hopper_jump"]["published"] = {"csv": str(csv_path), "methods": ["TCE"]}
    with pytest.raises(ValueError, match=r"tasks.hopper_jump.published lacks \['panel'\]"):
        task_suite.run(s, tmp_path / "out")
    s["tasks"]["hopper_jump"]["published"] = {"csv": str(csv_path), "panel": "hopper_jump", "methods": ["SAC"]}
    with pytest.raises(ValueError, match=r"no method 'SAC'; it has \['BBRL', 'TCE'\]"):
        task_suite.run(s, tmp_path / "out")


def test_the_hopper_arms_stand_beside_the_top_erl_papers_hopper_panel():
    tasks = _tasks("medium")
    for name in ("hopper_jump", "hopper_jump_observation", "hopper_jump_bmp_hold", "hopper_jump_bmp_fine",
                 "hopper_jump_reference_schedules"):
        assert tasks[name]["published"] == {"csv": "docs/results/published/top_erl_results.csv",
                                            "panel": "hopper_jump", "methods": ["TCE", "BBRL", "TOP-ERL"]}
    from erl.experiments.published import published_curves

    curves = published_curves(tasks["hopper_jump"]["published"], "tasks.hopper_jump.published")
    assert set(curves) == {"TCE", "BBRL", "TOP-ERL"}


def test_the_hold_arm_plans_the_bmp_over_the_reference_prodmps_tau():
    from hydra.utils import instantiate

    arm = _tasks("medium")["hopper_jump_bmp_hold"]
    assert arm["mps"] == ["bmp_hopper"] and arm["task"] == "hopper_jump_sparse"
    cfg = compose_train_config([f"mp={arm['mps'][0]}", f"task={arm['task']}", *arm["overrides"]])
    tau = compose_train_config(["mp=prodmp_hopper_reference"]).mp.tau
    mp = instantiate(cfg.mp, num_dof=3, duration=2.0)
    assert mp.hold_after == tau == 0.8 and mp.duration == 2.0


def test_the_fine_arm_has_the_hold_arms_knot_spacing_over_all_two_seconds():
    """13 control points over 2 s and 7 over 0.8 s: interior knots 2 / (13 - 3) = 0.8 / (7 - 3) = 0.2 s apart."""
    from hydra.utils import instantiate

    spacing = {}
    for name in ("hopper_jump_bmp_fine", "hopper_jump_bmp_hold"):
        arm = _tasks("medium")[name]
        cfg = compose_train_config([f"mp={arm['mps'][0]}", f"task={arm['task']}", *arm["overrides"]])
        mp = instantiate(cfg.mp, num_dof=3, duration=2.0)
        spacing[name] = float(mp.delta) * mp.span
    assert spacing == pytest.approx({"hopper_jump_bmp_fine": 0.2, "hopper_jump_bmp_hold": 0.2})


def test_the_reference_schedules_arm_decays_the_rates_as_tce_rl_does():
    """TCE_RL's agent: LinearLR(start 1, end_factor 0.01, total_iters = total_iterations = 10000), stepped once
    an iteration, so after i iterations the rate is lr (1 - 0.99 i / 10000); the hopper_jump arm's reaches 0 at 125."""
    from erl.run.setup import make_lr_schedules

    def rates(name: str) -> list:
        arm = _tasks("medium")[name]
        cfg = compose_train_config(["algo=tce_reference", f"task={arm['task']}", *arm["overrides"]])
        opt = torch.optim.SGD([torch.zeros(1, requires_grad=True)], lr=cfg.algo.policy_lr)
        (schedule,) = make_lr_schedules(cfg.algo, arm["iterations"], opt)
        out = []
        for _ in range(arm["iterations"]):
            opt.step()
            schedule.step()
            out.append(opt.param_groups[0]["lr"])
        return out

    arm = _tasks("medium")["hopper_jump_reference_schedules"]
    assert arm["mps"] == ["prodmp_hopper_reference"] and arm["iterations"] == 125
    expected = [1e-4 * (1 - 0.99 * i / 10000) for i in range(1, 126)]
    assert rates("hopper_jump_reference_schedules") == pytest.approx(expected, rel=1e-9)
    assert rates("hopper_jump")[-1] == pytest.approx(0.0, abs=1e-12)


def _job_order(t: dict) -> list[tuple[str, ...]]:
    """The (seed, mp, algo) of each run in the order Hydra's basic sweeper launches them."""
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.core.override_parser.overrides_parser import OverridesParser

    cmd = box_pushing.sweep_command(t, Path(t["sweep_dir"]))
    swept = [a for a in cmd[cmd.index("-m", cmd.index("erl.train")) + 1:] if a.split("=", 1)[0] in ("seed", "mp", "algo")]
    (jobs,) = BasicSweeper.split_arguments(OverridesParser.create().parse_overrides(swept), None)
    return [tuple(job) for job in jobs]


def test_reverse_runs_the_tasks_and_each_sweeps_runs_in_the_opposite_order():
    forward = _tasks("medium")
    backward = task_suite.task_settings(load_config("task_suite", "medium", sweep_root="/tmp/suite", reverse=True))
    assert list(backward) == list(reversed(forward))
    for name in ("reach", "hopper_jump"):
        jobs = _job_order(forward[name])
        assert len(jobs) == 4 and len(set(jobs)) == 4  # 2 seeds x 2 MPs x 1 algorithm
        assert _job_order(backward[name]) == jobs[::-1]
        assert {k: v for k, v in backward[name].items() if k not in ("seeds", "mps", "algos", "reverse")} == \
            {k: v for k, v in forward[name].items() if k not in ("seeds", "mps", "algos", "reverse")}
    with pytest.raises(ValueError, match="reverse must be true or false, got 'yes'"):
        task_suite.task_settings(load_config("task_suite", "short", sweep_root="/tmp/suite", reverse="yes"))


def test_metaworld_checkpoints_are_evaluated_on_held_out_variants_and_on_fresh_goals():
    """The five MT1 tasks: the final evaluation adds 50 other variants and fresh goals every reset (the
    papers' envs'); the arm trained on fresh goals needs neither (every evaluation's goals are new)."""
    tasks = _tasks("medium")
    for name in ("reach", "push", "pick_place", "door_open", "button_press"):
        assert tasks[name]["final_eval_variants"] == {"held_out_goals": ["task.variants_seed=1"],
                                                      "fresh_goals": ["task.goals=uniform"]}
    assert tasks["reach_uniform_goals"]["final_eval_variants"] == {}
    assert "task.goals=uniform" in tasks["reach_uniform_goals"]["overrides"]
    for variant in tasks["reach"]["final_eval_variants"].values():  # each composes to a task the schema knows
        compose_train_config(["task=metaworld", *tasks["reach"]["overrides"], *variant])
