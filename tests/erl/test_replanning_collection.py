"""Re-planned episodes on every collector: shards of ReplanningEnvs (collector=multiprocess|ray)
collect the batch one process collects, and every decision of an iteration samples with the
normaliser as of the iteration's start, which then merges all decisions' inputs."""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict

from erl.collect.collection import IterationSeeds, ShardFactory, close_collector, make_collector, shard_sizes, sync_weights
from erl.collect.replanning_env import ReplanningEnv, decisions
from erl.nets.policy import MEAN_KEY, WeightSampler, make_policy
from mp.bmp import BMP
from tasks.via_point import ViaPointEnv
from short_runs import nudge, run_decisions, train_via_point, without_perf

torch.set_num_threads(1)
N, R = 12, 25  # episodes per batch, control steps per decision (via point: 100 steps, so K = 4)


def _mp() -> BMP:
    return BMP(num_dof=2, duration=2.0, num_basis=6, end="vel", weights_scale=0.5)


def _collect(kind: str, iterations: int = 3, workers: int = 2):
    """``iterations`` collections of re-planned episodes, the policy changed between them (as by an
    update); per iteration: the decisions' rows, the policy as it was before the collection, and the
    normaliser's statistics after the batch's inputs were merged."""
    # one thread, as the workers (threads_per_worker=1): BLAS results depend on the thread count,
    # and an earlier test of the session may have changed it
    torch.set_num_threads(1)
    torch.manual_seed(0)
    mp = _mp()
    probe = ReplanningEnv(ViaPointEnv(batch_size=[N], seed=4), mp, R)
    policy = make_policy(probe.context_dim, mp.num_params)
    sampler = WeightSampler(policy)
    sizes = shard_sizes(N, workers)
    shards = [ShardFactory(ViaPointEnv, mp, sum(sizes[:w]), size, N, IterationSeeds(4), replan_every=R, seed=4)
              for w, size in enumerate(sizes)]
    env = ReplanningEnv(ViaPointEnv(batch_size=[N], seed=4), mp, R, reset_seed=IterationSeeds(4))
    collector = make_collector(kind, sampler, env=env, shards=shards, steps_per_episode=probe.num_decisions)
    out, batches = [], iter(collector)
    try:
        for _ in range(iterations):
            before = copy.deepcopy(policy)
            sync_weights(collector, sampler)
            data = next(batches)
            sampler.observe(data)  # merges nothing: decisions' inputs are merged after the update
            rows, _ = decisions(data)
            sampler.merge_inputs(rows["context"])
            norm = policy.module.norm
            out.append((rows, before, norm.mean.clone(), norm.var.clone(), float(norm.count)))
            nudge(policy)
    finally:
        close_collector(collector)
    return out


@pytest.fixture(scope="module")
def local():
    return _collect("local")


@pytest.mark.parametrize("kind", ["multiprocess", "ray"])
def test_workers_collect_the_replanned_batches_of_one_process(local, kind):
    if kind == "ray":
        pytest.importorskip("ray", reason="collector=ray needs Ray (pip install 'erl[ray]'; the test extra has it)")
    split = _collect(kind)
    for it, (a, b) in enumerate(zip(local, split)):
        rows_a, rows_b = a[0], b[0]
        for key in ("context", "weights", "weight_mean", "init_pos", "init_vel", "decision", "reward", "observation",
                    "pos_des", "vel_des", "episode_return"):
            assert torch.equal(rows_a[key], rows_b[key]), (it, key)
        assert torch.equal(a[2], b[2]) and torch.equal(a[3], b[3]) and a[4] == b[4], it


def test_every_decision_samples_with_the_normaliser_of_the_iteration_start(local):
    """Decisions 0..K-1 of an iteration are drawn by the policy as it was before the collection (its
    mean on the rows' inputs, the normaliser included); the normaliser then holds the moments of every
    input collected so far, computed here from all rows at once."""
    seen = []
    for it, (rows, before, mean, var, count) in enumerate(local):
        K = int(rows["decision"].max()) + 1
        assert K == 4 and rows.batch_size[0] == N * K
        with torch.no_grad():
            expected = before(TensorDict({"context": rows["context"]}, batch_size=rows.batch_size))[MEAN_KEY]
        torch.testing.assert_close(rows["weight_mean"], expected, rtol=0, atol=1e-6)
        seen.append(rows["context"].double())
        inputs = torch.cat(seen)
        assert count == inputs.shape[0] == N * K * (it + 1)
        torch.testing.assert_close(mean.double(), inputs.mean(0), rtol=0, atol=1e-5)
        torch.testing.assert_close(var.double(), inputs.var(0, unbiased=False), rtol=0, atol=1e-5)
    # decisions after the first see the physics: their inputs differ from the reset's
    rows = local[0][0]
    assert not torch.equal(rows["context"][rows["decision"] == 1], rows["context"][rows["decision"] == 0])


# ---------------------------------------------------------------------- erl.train
ARGS = ["mp=bmp", "eval_every=2", "num_eval=8", "checkpoint_every=1", "seed=3", "iterations=2", "algo.replan_every=25"]


@pytest.mark.parametrize("extra", [
    ["algo=tce"],
    ["algo=bbrl", "algo.kinodynamic=hard", "algo.max_vel=[1.0]", "algo.condition_on=desired"],
], ids=["tce", "bbrl-hard"])
def test_replanning_train_on_two_processes_equals_local(tmp_path, extra):
    runs = {name: train_via_point(tmp_path / name, *ARGS, *extra, *collector)
            for name, collector in (("local", []), ("mp", ["collector=multiprocess", "collector.workers=2"]))}
    assert len(runs["mp"]) == 2
    assert without_perf(runs["mp"]) == without_perf(runs["local"])
    if "algo.kinodynamic=hard" in extra:
        assert [r["train/vel_violation_rate"] for r in runs["mp"]] == [0.0, 0.0]


def test_box_pushing_shards_replan_as_the_whole_batch():
    """Box pushing's episodes, split into shards, step through their decisions bit for bit as one
    batch of all of them does (the physics of a row does not depend on the others)."""
    from erl.collect.collection import IterationSeeds
    from tasks.box_pushing import BoxPushingEnv

    gen = torch.Generator().manual_seed(0)
    mp = BMP(7, 8, duration=2.0, end="vel", weights_scale=0.3)
    weights = [torch.randn(4, mp.num_params, generator=gen) for _ in range(4)]

    def run(task):
        rows = slice(getattr(task, "episode_offset", 0), getattr(task, "episode_offset", 0) + task.batch_size[0])
        return run_decisions(ReplanningEnv(task, mp, 25, reset_seed=IterationSeeds(5)), lambda k, td: weights[k][rows])

    whole = run(BoxPushingEnv(batch_size=[4], seed=1))
    parts = [run(BoxPushingEnv(batch_size=[2], seed=1, shard=(offset, 4))) for offset in (0, 2)]
    assert len(whole) == 4
    for k, out in enumerate(whole):
        for key in ("context", ("rollout", "observation"), ("rollout", "pos_des"), ("rollout", "reward"),
                    ("rollout", "start_vel")):
            assert torch.equal(out[key], torch.cat([p[k][key] for p in parts])), (k, key)


def test_a_shard_own_sampling_entry_is_never_merged():
    from erl.collect.episodic_env import sampling_entry

    task = ViaPointEnv(batch_size=[3], seed=0, shard=(3, 6))
    entry = sampling_entry(task, torch.ones(3, 5), 7, 0, "cpu", whole_batch=False)
    assert entry["episode_index"].tolist() == [3, 4, 5] and entry["episodes"].tolist() == [6] * 3
    with pytest.raises(ValueError, match="reset_index must be 0, got 2"):
        sampling_entry(task, torch.ones(3, 5), 7, 2, "cpu", whole_batch=False)


def test_a_resumed_replanning_run_equals_an_uninterrupted_one(tmp_path, monkeypatch):
    """The normaliser merged after each update is in the checkpoint: a run stopped right after its
    checkpoint at iteration 2 and run again gives the metrics of one run straight through (the
    replanning sweep resumes so across sessions)."""
    import erl.train

    args = [*ARGS, "algo=tce", "eval_every=1", "iterations=4"]
    full = train_via_point(tmp_path / "full", *args)
    save = erl.train.save_checkpoint

    class Stop(Exception):
        pass

    def save_then_stop(run_dir, state):
        save(run_dir, state)
        if state["iteration"] == 2:
            raise Stop

    monkeypatch.setattr(erl.train, "save_checkpoint", save_then_stop)
    with pytest.raises(Stop):
        train_via_point(tmp_path / "split", *args)
    monkeypatch.setattr(erl.train, "save_checkpoint", save)
    split = train_via_point(tmp_path / "split", *args)
    assert len(split) == 4 and without_perf(split) == without_perf(full)
