"""collector=ray's weight sync through Ray's object store (erl.collect.ray_weights): after every
:func:`sync_weights` each Ray actor's policy holds exactly the learner's parameters and normaliser
buffers, and weights that do not fit the actors' policy are refused, naming the key."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from erl.collect.collection import ShardFactory, close_collector, make_collector, sync_weights
from erl.collect.ray_weights import RayObjectStoreWeightSyncScheme
from erl.nets.policy import WeightSampler, make_policy
from mp.bmp import BMP
from tasks.via_point import ViaPointEnv

ray = pytest.importorskip("ray", reason="collector=ray needs Ray (pip install 'erl[ray]'; the test extra has it)")


@pytest.fixture(scope="module")
def ray_collector():
    """A two-actor ``collector=ray`` over via-point shards, and the learner's sampler, in a local
    loopback Ray runtime of three CPUs that this process joined before (as a user's own
    ``ray.init``), so one more actor fits beside the two."""
    from erl.collect.collection import _init_local_ray

    if ray.is_initialized():
        pytest.skip("an earlier test left a Ray runtime in this process")
    torch.set_num_threads(1)
    torch.manual_seed(0)
    assert _init_local_ray(3, "127.0.0.1")
    mp = BMP(num_dof=2, duration=2.0, num_basis=4)
    sampler = WeightSampler(make_policy(3, mp.num_params))
    shards = [ShardFactory(ViaPointEnv, mp, 2 * w, 2, 4, None) for w in range(2)]
    collector = None
    try:
        collector = make_collector("ray", sampler, shards=shards)
        yield collector, sampler
    finally:
        if collector is not None:
            close_collector(collector)
        ray.shutdown()


def _flat(weights: TensorDict) -> dict[str, torch.Tensor]:
    return {".".join((k,) if isinstance(k, str) else k): v.detach().clone()
            for k, v in weights.items(include_nested=True, leaves_only=True)}


def _on_workers(collector) -> list[dict[str, torch.Tensor]]:
    """Each actor's policy as its collector holds it (the module it samples with), fetched from the actor."""
    return [_flat(TensorDict.from_module(ray.get(a.get_model.remote("policy")))) for a in collector.remote_collectors]


def _change(sampler: WeightSampler, k: int) -> None:
    """Other parameters and normaliser statistics, as an update and ``observe`` give."""
    with torch.no_grad():
        for p in sampler.parameters():
            p.add_(0.01 * (k + 1) * torch.randn_like(p))
        norm = sampler.policy.module.norm
        norm.mean.add_(0.5)
        norm.var.mul_(2.0)
        norm.count.add_(4.0)


def test_workers_hold_the_learners_weights_after_every_sync(ray_collector):
    collector, sampler = ray_collector
    assert isinstance(collector._weight_sync_schemes["policy"], RayObjectStoreWeightSyncScheme)
    batches = iter(collector)
    for k in range(3):
        _change(sampler, k)
        learner = _flat(TensorDict.from_module(sampler))
        before = _on_workers(collector)
        for w in before:  # the actors still hold older weights: the sync has something to do
            assert any(not torch.equal(w[key], learner[key]) for key in learner), k
        sync_weights(collector, sampler)
        for i, w in enumerate(_on_workers(collector)):
            assert w.keys() == learner.keys(), (k, i)
            for key in learner:
                assert torch.equal(w[key], learner[key]), (k, i, key)
            assert not torch.equal(w["policy.module.mean_net.0.weight"], before[i]["policy.module.mean_net.0.weight"])
            assert not torch.equal(w["policy.module.norm.mean"], before[i]["policy.module.norm.mean"])
        next(batches)  # the actors collect with them (and change their normaliser copies)


def test_weights_that_do_not_fit_the_workers_policy_are_refused(ray_collector):
    collector, sampler = ray_collector
    sync_weights(collector, sampler)
    held = _on_workers(collector)
    weights = TensorDict.from_module(sampler).data.clone()
    missing = weights.exclude(("policy", "module", "norm", "var"))
    with pytest.raises(ValueError, match=r"do not fit its policy \(missing policy\.module\.norm\.var\)"):
        collector.update_policy_weights_(missing)
    resized = weights.clone()
    n = weights["policy", "module", "mean_net", "0", "bias"].shape[0]
    resized["policy", "module", "mean_net", "0", "bias"] = torch.zeros(n + 1)
    with pytest.raises(ValueError, match=rf"mean_net\.0\.bias is \[{n + 1}\] torch\.float32, the policy's \[{n}\] "):
        collector.update_policy_weights_(resized)
    for w, h in zip(_on_workers(collector), held):  # nothing of either was applied
        assert all(torch.equal(w[key], h[key]) for key in h)
    _change(sampler, 0)
    sync_weights(collector, sampler)  # the actors still take weights that fit
    learner = _flat(TensorDict.from_module(sampler))
    for w in _on_workers(collector):
        assert all(torch.equal(w[key], learner[key]) for key in learner)


def test_a_ray_runtime_the_process_had_joined_stays_up_when_its_collectors_close(ray_collector):
    """Collectors made while this process is in a Ray runtime (here the fixture's; for a user, their
    own ``ray.init``) join it, and closing one leaves the runtime, and the other collector on it,
    running: erl stops only a cluster it started itself."""
    from erl.collect import collection

    collector, sampler = ray_collector
    mp = BMP(num_dof=2, duration=2.0, num_basis=4)
    second = make_collector("ray", WeightSampler(make_policy(3, mp.num_params)),
                            shards=[ShardFactory(ViaPointEnv, mp, 0, 2, 2, None)])
    assert second not in collection._STARTED_RAY and collector not in collection._STARTED_RAY
    next(iter(second))
    close_collector(second)
    assert ray.is_initialized()
    sync_weights(collector, sampler)  # the first collector's actors still answer
    assert next(iter(collector)).numel() == 4  # both shards of 2 episodes


def test_the_workers_of_a_cluster_erl_starts_keep_the_trainers_priority(ray_collector):
    """Ray would start its workers 15 nice levels below the process that starts the cluster; those that
    erl's cluster starts (a task here, beside the collector's two actors) run at this process's niceness,
    and the setting is not left in this process's environment."""
    import os

    @ray.remote(num_cpus=1)
    def niceness() -> int:
        return os.nice(0)

    assert ray.get(niceness.remote()) == os.nice(0)
    assert "RAY_worker_niceness" not in os.environ


def test_a_users_ray_worker_niceness_is_kept(monkeypatch):
    import os

    from erl.collect.collection import _workers_at_this_priority

    monkeypatch.setenv("RAY_worker_niceness", "7")
    with _workers_at_this_priority():
        assert os.environ["RAY_worker_niceness"] == "7"
    assert os.environ["RAY_worker_niceness"] == "7"
    monkeypatch.delenv("RAY_worker_niceness")
    with _workers_at_this_priority():
        assert os.environ["RAY_worker_niceness"] == "0"
    assert "RAY_worker_niceness" not in os.environ
