"""collector=multiprocess with a lost worker: a dead (or stuck) worker process fails the weight sync
or the collection with a CollectorError that names it, within a bounded time, and erl.train keeps
every finished iteration; nothing hangs, closing the collector included."""

from __future__ import annotations

import os
import re
import signal
import threading
import time

import pytest
import torch

from erl.collect.collection import (WORKER_TIMEOUT_S, CollectorError, IterationSeeds, ShardFactory, close_collector,
                                    make_collector, shard_sizes, sync_weights)
from erl.nets.policy import WeightSampler, make_policy
from erl.run.checkpoint import load_checkpoint
from mp.bmp import BMP
from tasks.via_point import ViaPointEnv
from short_runs import train_via_point

torch.set_num_threads(1)

#: the bound the tests give the collector: short, so that a regression fails fast rather than hangs
BOUND_S = 5.0
#: a stopped worker is killed this long after the stop, while the trainer waits on it
KILL_AFTER_S = 2.0
#: closing the collector (TorchRL's shutdown: terminate, then kill, the workers) stays well within this
CLOSE_S = 15.0


def _collector(worker_timeout: float = BOUND_S):
    """Two workers of two via-point episodes each, after one sync and one collected batch."""
    mp = BMP(num_dof=2, duration=2.0, num_basis=4)
    sampler = WeightSampler(make_policy(3, mp.num_params))
    n, sizes = 4, shard_sizes(4, 2)
    shards = [ShardFactory(ViaPointEnv, mp, sum(sizes[:w]), size, n, IterationSeeds(1), seed=1)
              for w, size in enumerate(sizes)]
    collector = make_collector("multiprocess", sampler, shards=shards, worker_timeout=worker_timeout)
    batches = iter(collector)
    sync_weights(collector, sampler)
    next(batches)  # the workers are up and answering
    return collector, sampler, batches


def _names(pid: int, how: str) -> str:
    """What the error must say about worker 1."""
    return re.escape(f"worker 1 (PID {pid}, {how})")


def _close_within_bound(collector) -> None:
    t0 = time.monotonic()
    close_collector(collector)
    assert time.monotonic() - t0 < CLOSE_S


@pytest.mark.long
@pytest.mark.timeout(300)
@pytest.mark.parametrize("when", ["before_sync", "during_sync", "during_collection"])
def test_dead_worker_raises_collector_error_naming_it(when):
    collector, sampler, batches = _collector()
    pid = collector.procs[1].pid
    killer = None
    try:
        if when == "before_sync":  # killed between two iterations: the next sync fails
            os.kill(pid, signal.SIGKILL)
            doing = "while sending the policy weights"
        else:
            # stopped, the worker can neither acknowledge weights nor deliver a batch: the trainer
            # is waiting on it for sure when the kill comes
            if when == "during_collection":
                sync_weights(collector, sampler)
            os.kill(pid, signal.SIGSTOP)
            killer = threading.Timer(KILL_AFTER_S, os.kill, (pid, signal.SIGKILL))
            killer.start()
            doing = "while sending the policy weights" if when == "during_sync" else "while collecting a batch"
        t0 = time.monotonic()
        with pytest.raises(CollectorError, match=_names(pid, "killed by signal SIGKILL") + " " + doing):
            if when == "during_collection":
                next(batches)
            else:
                sync_weights(collector, sampler)
        assert time.monotonic() - t0 < KILL_AFTER_S + BOUND_S  # found dead, not timed out
    finally:
        if killer is not None:
            killer.join()
        _close_within_bound(collector)


@pytest.mark.timeout(300)
def test_stuck_worker_fails_the_sync_after_worker_timeout():
    collector, sampler, _ = _collector(worker_timeout=2.0)
    pid = collector.procs[1].pid
    try:
        os.kill(pid, signal.SIGSTOP)  # alive, but never acknowledges
        t0 = time.monotonic()
        with pytest.raises(CollectorError, match=r"within worker_timeout=2 s .*" + re.escape(f"worker 1 (PID {pid})")):
            sync_weights(collector, sampler)
        assert 2.0 <= time.monotonic() - t0 < 2.0 + BOUND_S
    finally:
        os.kill(pid, signal.SIGKILL)
        _close_within_bound(collector)


def test_worker_timeout_is_checked():
    assert 0 < WORKER_TIMEOUT_S <= 60  # the documented default bound
    mp = BMP(num_dof=2, duration=2.0, num_basis=4)
    shards = [ShardFactory(ViaPointEnv, mp, 0, 2, 2, None)]  # refused before any worker starts
    sampler = WeightSampler(make_policy(3, mp.num_params))
    for bad in (0, -1.0, float("inf"), float("nan"), "5"):
        with pytest.raises(ValueError, match=f"worker_timeout must be a positive, finite number of seconds .*got {bad!r}"):
            make_collector("multiprocess", sampler, shards=shards, worker_timeout=bad)


@pytest.mark.timeout(400)
def test_train_keeps_finished_iterations_when_a_worker_dies(tmp_path, monkeypatch):
    """erl.train: worker 1 killed after two finished iterations (of three, checkpointed only at the
    end) fails the run with CollectorError naming the worker, and the checkpoint holds both."""
    import erl.train

    calls, killed = [], []

    def sync_then_kill(collector, sampler):
        calls.append(1)
        if len(calls) == 3:  # iteration 2's sync: iterations 0 and 1 are done
            killed.append(collector.procs[1].pid)
            os.kill(killed[0], signal.SIGKILL)
            killed.append(time.monotonic())
        return sync_weights(collector, sampler)

    monkeypatch.setattr(erl.train, "sync_weights", sync_then_kill)
    run = tmp_path / "run"
    with pytest.raises(CollectorError) as info:
        train_via_point(run, "iterations=3", "checkpoint_every=3", "collector=multiprocess", "collector.workers=2")
    message = str(info.value)
    assert "collector=multiprocess failed while collecting iteration 2" in message
    assert re.search(_names(killed[0], "killed by signal SIGKILL"), message), message
    assert "rerun the same command to resume" in message
    assert load_checkpoint(run)["iteration"] == 2
    assert time.monotonic() - killed[1] < BOUND_S + CLOSE_S  # found, checkpointed and closed
