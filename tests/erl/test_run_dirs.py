"""One run per directory: the lock, directories named by the overrides that change what is trained,
preflight's refusal of sweeps whose jobs would share one, starting over without an earlier run's
files, refused configs leaving no directory, Ctrl-C answered in one line, and the thread default."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from erl.run.devices import torch_threads
from erl.run.preflight import check_sweep
from erl.run.rundir import MAX_SUFFIX, RunLock, RunLockedError, override_suffix
from short_runs import VIA_POINT, train_via_point

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[2]
TRAIN = [sys.executable, "-m", "erl.train", *VIA_POINT, "iterations=1", "num_eval=4"]


def _run(args, **kw):
    return subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "OMP_NUM_THREADS": "1"}, **kw)


# ---------------------------------------------------------------------- names
def test_the_suffix_names_what_changes_the_training_sorted():
    assert override_suffix(["mp=prodmp", "seed=3", "algo=bbrl", "task=via_point", "iterations=9", "logger=[csv]",
                            "collector.workers=4", "num_threads=2", "progress=false", "name=x"]) == ""
    assert override_suffix(["seed=1", "algo.policy_lr=0.001", "+algo.kinodynamic=hard", "budget=full"]) == \
        ",algo.kinodynamic=hard,algo.policy_lr=0.001,budget=full"
    assert override_suffix(["task.xml=a/b.xml"]) == ",task.xml=a_b.xml"


def test_long_suffixes_stay_apart():
    a = [f"algo.max_vel=[{','.join(['1.0'] * 40)}]", "algo.policy_lr=0.001"]
    b = [f"algo.max_vel=[{','.join(['1.0'] * 40)}]", "algo.policy_lr=0.0003"]
    sa, sb = override_suffix(a), override_suffix(b)
    assert len(sa) <= MAX_SUFFIX + 1 and len(sb) <= MAX_SUFFIX + 1 and sa != sb


def test_a_multirun_over_any_key_gives_each_job_its_directory(tmp_path):
    """The issue's probe: a sweep over the learning rate trained both jobs into one directory."""
    proc = _run([*TRAIN[:3], "-m", *TRAIN[3:], "algo.policy_lr=0.001,0.0003", f"hydra.sweep.dir={tmp_path}"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    dirs = sorted((p.parent for p in tmp_path.rglob("checkpoint.pt")), key=lambda d: "0.001" in d.parent.name)
    assert len(dirs) == 2
    for d, lr in zip(dirs, ("0.0003", "0.001")):
        # the group's name: the choices, then every override that changes the training, sorted
        assert d.parent.name.startswith("tce_bmp_via_point,algo.critic.hidden=[16],") and d.name == "seed_0"
        assert f",algo.policy_lr={lr}," in d.parent.name
        assert f"policy_lr: {lr}" in (d / "config.yaml").read_text()
        assert f"algo.policy_lr={lr}" in (d / ".hydra" / "overrides.yaml").read_text()


def test_preflight_refuses_jobs_that_would_share_a_directory():
    with pytest.raises(ValueError) as err:
        check_sweep([*VIA_POINT, "iterations=1", "algo.policy_lr=0.001,0.0003"],
                    hydra_overrides=["hydra.sweep.dir=logs/x", "hydra.sweep.subdir=same/seed_${seed}"])
    text = str(err.value)
    assert "1 run directories would each hold several" in text and "logs/x/same/seed_0" in text
    assert "algo.policy_lr=0.001" in text and "algo.policy_lr=0.0003" in text
    # the default names tell them apart, also for the kinodynamic line of docs/training.md
    check_sweep([*VIA_POINT, "iterations=1", "algo.policy_lr=0.001,0.0003", "algo.kinodynamic=none,penalty", "algo.max_vel=[1.0]"],
                hydra_overrides=["hydra.sweep.dir=logs/x"])


# ---------------------------------------------------------------------- the lock
_HOLD = ("import sys, time; from erl.run.rundir import RunLock; "
         "lock = RunLock(sys.argv[1]).__enter__(); print('held', flush=True); time.sleep(600)")


def test_a_second_process_fails_at_once_naming_the_holder(tmp_path):
    holder = subprocess.Popen([sys.executable, "-c", _HOLD, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        t0 = time.perf_counter()
        with pytest.raises(RunLockedError, match=rf"in use by another run: PID {holder.pid} \('-c "):
            RunLock(tmp_path).__enter__()
        assert time.perf_counter() - t0 < 1.0
    finally:
        holder.kill()
        holder.wait()
    with RunLock(tmp_path):  # the kernel released the killed holder's lock
        pass


def test_train_refuses_a_directory_another_run_holds(tmp_path):
    (tmp_path / "metrics.csv").write_text("kept\n")
    with RunLock(tmp_path):
        proc = _run([*TRAIN, f"hydra.run.dir={tmp_path}", "resume=false"])
    assert proc.returncode != 0
    assert "RunLockedError" in proc.stderr and f"PID {os.getpid()}" in proc.stderr, proc.stderr[-2000:]
    assert (tmp_path / "metrics.csv").read_text() == "kept\n"  # nothing of the holder's was touched
    assert not (tmp_path / "checkpoint.pt").exists()


_TRY = ("import sys; from erl.run.rundir import RunLock, RunLockedError\n"
        "try:\n    RunLock(sys.argv[1]).__enter__()\n"
        "except RunLockedError:\n    print('refused')\nelse:\n    print('taken')")


def test_the_lock_nests_within_its_holder(tmp_path):
    """erl.train's main holds the lock around train(), which takes it again: the inner one shares
    it (a second flock of the holder's own would be refused), and only the outer one releases it."""
    try_lock = lambda: _run([sys.executable, "-c", _TRY, str(tmp_path)]).stdout.strip()
    with RunLock(tmp_path):
        with RunLock(tmp_path):
            pass
        assert try_lock() == "refused"  # still held after the inner one's exit
    assert try_lock() == "taken"


def _snapshot(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.long
@pytest.mark.parametrize("launch", ["run", "joblib sweep"])
def test_a_refused_job_leaves_the_holders_directory_as_it_was(tmp_path, launch):
    """Hydra writes a job's .hydra/ record and opens its log before the task runs: a refused job
    must not have overwritten the holder's record (config.yaml, overrides.yaml, hydra.yaml), written
    into its train.log, or left any file there."""
    run = tmp_path / "group" / "seed_0"
    (run / ".hydra").mkdir(parents=True)
    for name in ("config.yaml", "hydra.yaml", "overrides.yaml"):
        (run / ".hydra" / name).write_text(f"the holder's {name}\n")
    (run / "train.log").write_text("the holder's log\n")
    (run / "metrics.csv").write_text("kept\n")
    holder = subprocess.Popen([sys.executable, "-c", _HOLD, str(run)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        before = _snapshot(run)
        if launch == "run":
            args = [*TRAIN, f"hydra.run.dir={run}"]
        else:
            args = [*TRAIN[:3], "-m", *TRAIN[3:], "hydra/launcher=local", "hydra.launcher.n_jobs=1",
                    f"hydra.sweep.dir={run.parent}", f"hydra.sweep.subdir={run.name}"]
        proc = _run(args)
        assert proc.returncode != 0
        assert f"in use by another run: PID {holder.pid}" in proc.stderr + proc.stdout, proc.stderr[-3000:]
        assert _snapshot(run) == before  # byte for byte, and no file added
    finally:
        holder.kill()
        holder.wait()


# ---------------------------------------------------------------------- starting over
def test_resume_false_leaves_nothing_of_the_earlier_run(tmp_path):
    run = tmp_path / "run"
    train_via_point(run, "iterations=2", "logger=[csv,mcap]", "logger.mcap.log_every=1")
    for stale in ("eval/eval.json", "tensorboard/events.out.tfevents.1", "rollouts.rrd", "rollouts_old.mcap"):
        (run / stale).parent.mkdir(exist_ok=True)
        (run / stale).write_text("earlier run")
    assert (run / "rollouts.mcap").exists()
    rows = train_via_point(run, "iterations=1", "resume=false", "logger=[csv]")
    assert len(rows) == 1
    assert sorted(p.name for p in run.iterdir()) == [".lock", "checkpoint.pt", "config.yaml", "metrics.csv",
                                                     "version.json"]
    assert [r["iteration"] for r in json.loads((run / "version.json").read_text())] == [0]  # this run's record only


# ---------------------------------------------------------------------- refused configs, Ctrl-C
@pytest.mark.parametrize("bad", [["iterations=0"], ["mp=promp", "algo.replan_every=25"]])
def test_a_refused_config_leaves_no_run_directory(tmp_path, bad):
    run = tmp_path / "name" / "group" / "seed_0"
    proc = _run([*TRAIN, *bad, f"hydra.run.dir={run}"])
    assert proc.returncode != 0 and "ValueError" in proc.stderr
    assert not (tmp_path / "name").exists()


def test_ctrl_c_prints_one_line_and_records_it(tmp_path):
    run = tmp_path / "run"
    proc = subprocess.Popen([*TRAIN[:-2], "iterations=500", "checkpoint_every=1", f"hydra.run.dir={run}"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"},
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 240
    while not (run / "checkpoint.pt").exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "interrupted; the last checkpoint holds iteration" in lines[0], err[-2000:]
    assert "rerun the same command to resume" in lines[0]
    assert "interrupted" in (run / "train.log").read_text()


# ---------------------------------------------------------------------- threads
def test_threads_default_to_every_core_and_are_shared_under_a_parallel_launcher(monkeypatch):
    import erl.run.devices as devices

    cores = len(os.sched_getaffinity(0))
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    assert torch_threads(3) == (3, "num_threads")  # the config's num_threads, not the whole config
    n, why = torch_threads(None)
    assert n == cores and "every core" in why
    monkeypatch.setattr(devices, "parallel_jobs", lambda: 2)
    n, why = torch_threads(None)
    assert n == max(1, cores // 2) and "2 jobs at once" in why


@pytest.mark.parametrize("value, threads", [("1", 1), ("3", 3), (" 2 ", 2), ("4,2", 4)])
def test_threads_follow_omp_num_threads_when_the_config_leaves_them_open(monkeypatch, value, threads):
    """A process started with OMP_NUM_THREADS=1 (a test worker, a cluster job given one core) keeps to
    it, rather than taking every core; the config's num_threads still wins."""
    import erl.run.devices as devices

    monkeypatch.setenv("OMP_NUM_THREADS", value)
    monkeypatch.setattr(devices, "parallel_jobs", lambda: 2)  # the environment wins over the launcher's share
    n, why = torch_threads(None)
    assert n == threads and f"OMP_NUM_THREADS={value.strip()}" in why
    assert torch_threads(5) == (5, "num_threads")


@pytest.mark.parametrize("value", ["0", "-1", "four", "1.5", ","])
def test_a_bad_omp_num_threads_is_named(monkeypatch, value):
    monkeypatch.setenv("OMP_NUM_THREADS", value)
    with pytest.raises(ValueError, match=r"OMP_NUM_THREADS=.*not a positive integer"):
        torch_threads(None)


def test_the_committed_box_pushing_sweep_resumes_in_its_directories():
    """The experiment's sweep command names its runs by their choices, so rerunning it finds the 16
    committed runs (the default names would add budget=full and start 16 new ones)."""
    from hydra import compose, initialize_config_dir

    import erl.run.config  # noqa: F401  (registers the schemas the options extend)
    from erl.experiments import box_pushing
    from erl.experiments.common import load_config
    from erl.run.paths import conf_dir
    from erl.run.preflight import job_dir, job_overrides

    s = load_config("box_pushing", "medium")
    cmd = box_pushing.sweep_command(s, Path(s["sweep_dir"]))
    overrides = cmd[cmd.index("-m", 3) + 1:]
    with initialize_config_dir(version_base="1.3", config_dir=str(conf_dir())):
        dirs = [job_dir(compose("config", overrides=job, return_hydra_config=True), num)
                for num, job in enumerate(job_overrides(overrides))]
    assert len(dirs) == 16 and len(set(dirs)) == 16
    for d in dirs:
        assert (ROOT / d / "metrics.csv").exists(), d
