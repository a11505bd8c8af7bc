"""scripts/background_sweeps.sh keeps what the worktrees' sweeps computed: `collect` brings only what a
sweep wrote since its worktree's commit (never a committed copy over a newer file here), and `start`
collects an idle worktree before it replaces it, also while the other worktree's sweep runs.

Each test runs the script in a scratch repository (the script, stub sweeps that exit at once and a
stub migration) with the worktrees and logs in tmp_path, never this checkout's."""

from __future__ import annotations

import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RESULT = "docs/results/box_pushing_reference/random_start"

pytestmark = pytest.mark.skipif(not (shutil.which("git") and shutil.which("pgrep") and shutil.which("tar")),
                                reason="needs git, pgrep and tar")


def _git(repo: Path, *args: str) -> str:
    return subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", "-C", str(repo), *args],
                          check=True, capture_output=True, text=True).stdout


@pytest.fixture
def repo(tmp_path):
    """A repository with the script, stub sweeps, a committed run and a committed final evaluation."""
    main = tmp_path / "main"
    (main / "scripts").mkdir(parents=True)
    shutil.copy(ROOT / "scripts/background_sweeps.sh", main / "scripts")
    for stub in ("reference_sweep.sh", "task_suite_sweep.sh"):
        (main / "scripts" / stub).write_text("exit 0\n")
    (main / "scripts/migrate_docs_results_once.py").write_text("")  # what it migrates is tested elsewhere
    run = main / RESULT / "runs/tce_bmp/seed_0"
    run.mkdir(parents=True)
    (run / "metrics.csv").write_text("iteration\n0\n")
    (main / RESULT / "box_pushing_final_eval.csv").write_text("mode,seeds\ntce_bmp,2\n")
    (main / "docs/results/task_suite").mkdir(parents=True)
    (main / "docs/results/task_suite/README.md").write_text("")
    _git(main, "init", "-q")
    _git(main, "add", "-A")
    _git(main, "commit", "-q", "-m", "results")
    env = {**os.environ, "SWEEP_WORKTREE": str(tmp_path / "sweep"), "SUITE_WORKTREE": str(tmp_path / "suite"),
           "SWEEP_LOG_DIR": str(tmp_path)}
    for name in ("sweep", "suite"):
        _git(main, "worktree", "add", "-q", "--detach", str(tmp_path / name), "HEAD")
    return main, tmp_path / "sweep", tmp_path / "suite", env


def _script(main: Path, env: dict, command: str) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", "scripts/background_sweeps.sh", command], cwd=main, env=env,
                          capture_output=True, text=True, timeout=120)


def test_collect_brings_what_a_sweep_wrote_and_keeps_a_newer_file_here(repo):
    main, sweep, _, env = repo
    new_run = sweep / RESULT / "runs/tce_bmp/seed_1/metrics.csv"
    new_run.parent.mkdir(parents=True)
    new_run.write_text("iteration\n0\n1\n")
    (sweep / RESULT / "runs/tce_bmp/seed_0/.lock").write_text("")
    # evaluated here since the worktree's commit, over one seed more; the worktree holds the committed copy
    (main / RESULT / "box_pushing_final_eval.csv").write_text("mode,seeds\ntce_bmp,3\n")
    out = _script(main, env, "collect")
    assert out.returncode == 0, out.stderr
    assert (main / RESULT / "runs/tce_bmp/seed_1/metrics.csv").read_text() == "iteration\n0\n1\n"
    assert (main / RESULT / "box_pushing_final_eval.csv").read_text() == "mode,seeds\ntce_bmp,3\n"
    assert not (main / RESULT / "runs/tce_bmp/seed_0/.lock").exists()
    # a final evaluation the sweep itself wrote comes back
    (sweep / RESULT / "box_pushing_final_eval.csv").write_text("mode,seeds\ntce_bmp,4\n")
    assert _script(main, env, "collect").returncode == 0
    assert (main / RESULT / "box_pushing_final_eval.csv").read_text() == "mode,seeds\ntce_bmp,4\n"


def test_start_collects_an_idle_worktree_while_the_other_sweep_runs(repo):
    main, sweep, suite, env = repo
    new_run = sweep / RESULT / "runs/tce_bmp/seed_1/metrics.csv"
    new_run.parent.mkdir(parents=True)
    new_run.write_text("iteration\n0\n")
    # a sweep process working in the suite's worktree (the script finds sweeps by command line and cwd)
    running = subprocess.Popen(["bash", "-c", "exec -a fake_sweep.sh sleep 60"], cwd=suite)
    try:
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and b"fake_sweep.sh" not in Path(f"/proc/{running.pid}/cmdline").read_bytes():
            time.sleep(0.05)
        out = _script(main, env, "start")
    finally:
        running.kill()
        running.wait()
    # the idle sweep worktree's run came back before anything replaced the worktree, and start stopped for a commit
    assert out.returncode == 1, out.stdout + out.stderr
    assert "commit them" in out.stderr
    assert (main / RESULT / "runs/tce_bmp/seed_1/metrics.csv").read_text() == "iteration\n0\n"
    assert new_run.exists()


@pytest.mark.parametrize("reference_rc", [0, 1])
def test_start_gives_the_suite_the_reference_sweeps_core_once_that_sweep_is_done(repo, reference_rc):
    """After the reference sweep exits 0 (and only then), a second suite process runs the Meta-World tasks
    in reverse order in the suite's worktree, beside the first (hopper, then Meta-World forward)."""
    main, sweep, suite, env = repo
    calls = sweep.parent / "calls.txt"
    (main / "scripts/reference_sweep.sh").write_text(f'echo "reference $PWD" >> {calls}\nexit {reference_rc}\n')
    (main / "scripts/task_suite_sweep.sh").write_text(f'echo "suite $PWD $*" >> {calls}\n')
    _git(main, "commit", "-q", "-am", "stub sweeps that say where they ran")
    out = _script(main, env, "start")
    assert out.returncode == 0, out.stdout + out.stderr
    expected = 4 if reference_rc == 0 else 3
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and (not calls.exists() or len(calls.read_text().splitlines()) < expected):
        time.sleep(0.05)
    time.sleep(0.5)  # a fifth line, were there one, would be here by now
    metaworld = "only=[reach,push,pick_place,door_open,button_press,reach_uniform_goals]"
    lines = sorted(calls.read_text().splitlines())
    assert f"reference {sweep}" in lines
    assert f"suite {suite} {metaworld} launcher=null final_eval_jobs=1" in lines
    assert sum(line.startswith(f"suite {suite} only=[hopper_jump,") for line in lines) == 1
    reverse = f"suite {suite} {metaworld} reverse=true launcher=null final_eval_jobs=1"
    assert (reverse in lines) == (reference_rc == 0)
    assert len(lines) == expected, lines
