"""SIGKILL a training run at random moments (6 kills: 2 during start-up, 4 inside iterations), relaunch
the same command each time, and check what the run directory holds at the end: every metrics.csv
row once, equal to an uninterrupted run; every logged MCAP episode and scalar once, none lost.

The kill moments are drawn in units of the reference run's own start-up time and iteration time, so
the schedule means the same on a fast machine and a loaded one (absolute delays let a fast CI machine
finish the run after a few kills). Each launch costs a Python start-up, so the kills are few and
the run long enough (30 iterations, a checkpoint every 3) that none of them lands after its end."""

from __future__ import annotations

import os
import random
import statistics
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest

from erl.logging import read_mcap
from erl.run.metrics import read_metrics
from short_runs import without_perf

ROOT = Path(__file__).resolve().parents[2]
ITERATIONS = 30
ARGS = ["task=via_point", "algo=bbrl", "mp=bmp", "progress=false", "eval_every=0", "num_threads=1",
        "algo.num_envs=8", "algo.episodes_per_env=2", "algo.policy_epochs=2", "algo.critic_epochs=2",
        "algo.critic.hidden=[16]", "logger=[csv,mcap]", "logger.mcap.log_every=1", "logger.mcap.num_episodes=2",
        "checkpoint_every=3", f"iterations={ITERATIONS}", "seed=5"]
KILLS = 6


def _launch(run_dir: Path) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([sys.executable, "-m", "erl.train", *ARGS, f"hydra.run.dir={run_dir}"], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _rows(run: Path) -> int:
    """metrics.csv rows written so far (the file is replaced whole, atomically)."""
    try:
        return max(0, len((run / "metrics.csv").read_text().splitlines()) - 1)
    except OSError:
        return 0


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted run, its start-up time (launch to the first metrics row) and its median
    iteration time (between consecutive rows' wall times)."""
    run = tmp_path_factory.mktemp("reference")
    start = time.monotonic()
    proc = _launch(run)
    while _rows(run) == 0 and proc.poll() is None:
        time.sleep(0.01)
    startup = time.monotonic() - start
    assert proc.wait(timeout=300) == 0, proc.stderr.read()
    wall = [float(r["perf/wall_time"]) for r in read_metrics(run / "metrics.csv")]
    return run, startup, statistics.median(b - a for a, b in zip(wall, wall[1:]))


@pytest.mark.long
def test_random_kills_lose_and_duplicate_nothing(tmp_path, reference):
    reference, startup, iteration = reference
    rng = random.Random(0)
    run = tmp_path / "run"
    kills = 0
    while kills < KILLS:
        proc = _launch(run)
        if kills < 2:  # during start-up: before or just after the loggers open
            # at a drawn moment of the reference's start-up, or at this launch's first row if it starts up
            # faster than the reference did (the reference may have been timed on a busier machine)
            deadline, before = time.monotonic() + rng.uniform(0.2, 1.0) * startup, _rows(run)
            while time.monotonic() < deadline and _rows(run) == before and proc.poll() is None:
                time.sleep(0.005)
        else:  # inside the iterations: after 0-2 more metrics rows, at a random moment of the next
            target = _rows(run) + rng.randint(0, 2)
            while _rows(run) <= target and proc.poll() is None:
                time.sleep(0.005)
            time.sleep(rng.uniform(0.0, 1.0) * iteration)
        if proc.poll() is not None:
            break
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        kills += 1
    while True:  # the same command until it finishes
        proc = _launch(run)
        if proc.wait(timeout=300) == 0:
            break
        pytest.fail(f"a relaunch failed: {proc.stderr.read()[-2000:]}")
    assert kills == KILLS, f"only {kills} kills landed before the run finished; kill sooner"

    rows = read_metrics(run / "metrics.csv")
    assert [int(r["iteration"]) for r in rows] == list(range(ITERATIONS))  # none lost, none twice
    assert without_perf(rows) == without_perf(read_metrics(reference / "metrics.csv"))  # and the same numbers
    assert not list(run.glob("*.tmp"))

    with warnings.catch_warnings(record=True):  # files of killed launches may be cut or empty
        warnings.simplefilter("always")
        logged = read_mcap(run)
    keys = [(ep.iteration, ep.episode) for ep in logged.episodes]
    assert len(keys) == len(set(keys))
    assert sorted({it for it, _ in keys}) == list(range(ITERATIONS))  # every iteration's episodes
    assert all(sum(1 for it, _ in keys if it == i) == 2 for i in range(ITERATIONS))
    steps, values = logged.scalars["train/return"]
    assert steps.tolist() == list(range(ITERATIONS))
    assert values.tolist() == pytest.approx([r["train/return"] for r in rows])
