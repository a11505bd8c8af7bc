"""erl.plot: one panel per task, one curve per (algorithm, MP), mean and bootstrap CI over seeds
on the interactions all seeds reached, and clear errors."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import yaml

from erl import plot


def _run(root, task, reward, algo, mp, seed, n, value):
    d = root / f"{algo}_{mp}_{task}" / f"seed_{seed}"
    d.mkdir(parents=True)
    cfg = {"seed": seed, "algo": {"name": algo}, "mp": {"_target_": f"mp.{mp}"},
           "task": {"_target_": f"tasks.{task}", **({"reward": reward} if reward else {})}}
    (d / "config.yaml").write_text(yaml.safe_dump(cfg))
    lines = ["iteration,train/interactions,train/success_rate"]
    lines += [f"{i},{(i + 1) * 1000},{value(i)}" for i in range(n)]
    (d / "metrics.csv").write_text("\n".join(lines) + "\n")


@pytest.fixture
def sweep(tmp_path):
    for seed, n in enumerate((20, 20, 12)):
        _run(tmp_path, "BoxPushingEnv", "dense", "tce", "BMP", seed, n, lambda i, s=seed: min(1, 0.05 * i + 0.01 * s))
        _run(tmp_path, "BoxPushingEnv", "dense", "bbrl", "ProDMP", seed, 20, lambda i: 0.02 * i)
    _run(tmp_path, "ViaPointEnv", None, "tce", "ProMP", 0, 20, lambda i: 0.5)
    return tmp_path


def test_groups_by_task_algo_mp_with_project_names(sweep):
    curves = plot.group_curves(plot.collect_runs(sweep, "train/success_rate"))
    assert sorted(curves) == [("Box pushing (dense reward)", "BBRL", "ProDMP"), ("Box pushing (dense reward)", "TCE", "BMP"),
                              ("Via point", "TCE", "ProMP")]
    c = curves[("Box pushing (dense reward)", "TCE", "BMP")]
    assert c.num_seeds == 3 and c.short_seeds == {2: 12_000.0}
    np.testing.assert_array_equal(c.x, np.arange(1, 13) * 1000.0)  # what all three seeds reached
    expected = np.mean([[min(1, 0.05 * i + 0.01 * s) for i in range(12)] for s in range(3)], axis=0)
    np.testing.assert_allclose(c.mean, expected)
    assert (c.lo <= c.mean + 1e-12).all() and (c.mean <= c.hi + 1e-12).all()


def test_plot_writes_one_panel_per_task(sweep, tmp_path):
    import matplotlib.image

    out = plot.plot_sweep(sweep, out=tmp_path / "fig" / "success.png")
    h, w = matplotlib.image.imread(out).shape[:2]
    assert w > 1.8 * h  # two panels side by side


def test_cli_names_a_missing_metric_and_a_missing_directory(sweep, tmp_path):
    res = subprocess.run([sys.executable, "-m", "erl.plot", str(sweep), "--metric", "eval/nope"], capture_output=True, text=True)
    assert res.returncode == 2 and "'eval/nope'" in res.stderr and "train/success_rate" in res.stderr
    assert "Traceback" not in res.stderr
    res = subprocess.run([sys.executable, "-m", "erl.plot", str(tmp_path / "missing")], capture_output=True, text=True)
    assert res.returncode == 2 and "is not a directory" in res.stderr
