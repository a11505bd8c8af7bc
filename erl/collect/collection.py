"""Episode collection through TorchRL's collectors: ``collector=local|multiprocess|ray``.

One iteration's batch of ``N`` episodes is one step of :class:`erl.collect.episodic_env.EpisodicEnv`.
``local`` steps it in this process with TorchRL's ``Collector``. ``multiprocess`` and ``ray`` split
it into ``workers`` shards of consecutive episodes (tasks built with ``shard=(offset, N)``, see
:mod:`tasks.sharding`), each an episodic env of its own run by TorchRL's ``MultiSyncCollector``
(processes) or ``RayCollector`` (Ray actors) with a copy of the sampler. Shards draw the whole
batch's contexts and keep their own rows, and :class:`erl.nets.policy.WeightSampler` draws episode
``i``'s noise as row ``i`` of the batch's, so every kind collects the same batch for the same seed
(:func:`erl.collect.episodic_env.episodes` puts the rows back in episode order). With
``algo.replan_every`` the shards are :class:`erl.collect.replanning_env.ReplanningEnv`s, ``K``
steps per episode, and :func:`erl.collect.replanning_env.decisions` puts them back in order.

What erl adds to TorchRL here, and why: the shard factories (TorchRL splits frames over workers,
not one env's episodes), :func:`sync_weights` (a sampler's normaliser buffers must travel with
its parameters), the Ray actors' weight sync through Ray's object store
(:mod:`erl.collect.ray_weights`: TorchRL's own opens sockets on every interface), and
:class:`CollectorError` for a lost worker. ``multiprocess`` watches its
worker processes: TorchRL 0.15's weight sync waits for each worker's acknowledgment on a queue
without a timeout, so a dead worker would hang it forever; erl raises :class:`CollectorError`
naming the worker (index, PID, exit code or signal) instead, within ``worker_timeout`` seconds
(:data:`WORKER_TIMEOUT_S` by default) for a worker that does not answer at all.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import signal
import threading
import time
import weakref
from dataclasses import dataclass
from typing import Any, Callable

import torch
from tensordict import TensorDict
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import EnvBase
from torchrl.weight_update import MultiProcessWeightSyncScheme

from erl.collect.episodic_env import EpisodicEnv
from erl.collect.ray_weights import RayObjectStoreWeightSyncScheme
from erl.collect.replanning_env import CONDITION_ON, ReplanningEnv
from erl.run.signatures import parameters
from tasks.protocol import check_task

__all__ = ["iteration_seed", "IterationSeeds", "ShardFactory", "shard_sizes", "make_collector", "sync_weights",
           "close_collector",
           "CollectorError", "KINDS", "WORKER_TIMEOUT_S"]

log = logging.getLogger(__name__)

KINDS = ("local", "multiprocess", "ray")

#: seconds a ``multiprocess`` worker gets to acknowledge the policy weights before the sync fails
#: with :class:`CollectorError`; acknowledging takes milliseconds, so this only has to outlast a
#: busy machine. A worker that has died is reported at once, whatever this bound.
WORKER_TIMEOUT_S = 30.0

#: how often, in seconds, a watched weight sync looks at the worker processes
_POLL_S = 0.1


class CollectorError(RuntimeError):
    """A collector lost a worker (a Ray actor or process died) during a collection."""


def iteration_seed(seed: int, iteration: int) -> int:
    """Seed of one iteration: a resumed run draws exactly what an uninterrupted one does."""
    return (int(seed) * 1_000_003 + int(iteration) * 7919 + 17) % (2**31 - 1)


@dataclass(frozen=True)
class IterationSeeds:
    """``k -> iteration_seed(seed, start + k)``: the seed of an episodic env's ``k``-th reset
    (a picklable ``reset_seed`` for envs built in other processes)."""

    seed: int
    start: int = 0

    def __call__(self, k: int) -> int:
        return iteration_seed(self.seed, self.start + k)


def shard_sizes(num_episodes: int, workers: int) -> list[int]:
    """Episodes per worker: as equal as possible, the first ``num_episodes % workers`` one more."""
    if workers < 1 or workers > num_episodes:
        raise ValueError(f"collector.workers must be in [1, {num_episodes}] (the batch's episodes), got {workers}")
    base, extra = divmod(num_episodes, workers)
    return [base + (w < extra) for w in range(workers)]


class ShardFactory:
    """Builds, in a worker, the episodic env of episodes ``offset .. offset + size - 1`` of a batch of
    ``total``: ``task_factory(batch_size=[size], shard=(offset, total), **task_kwargs)`` seen by
    :class:`EpisodicEnv` with ``reset_seed`` (and ``weight_map``), or, with ``replan_every``, by
    :class:`erl.collect.replanning_env.ReplanningEnv` (``condition_on``; ``weight_map`` then holds
    one map per decision). Torch (and, where the task takes ``num_threads``, the physics) run on
    ``threads`` threads."""

    def __init__(self, task_factory: Callable[..., EnvBase], mp, offset: int, size: int, total: int,
                 reset_seed: Callable[[int], int] | None, threads: int = 1, weight_map=None,
                 replan_every: int | None = None, condition_on: str = CONDITION_ON[0], **task_kwargs: Any):
        self.task_factory, self.mp, self.weight_map = task_factory, mp, weight_map
        self.offset, self.size, self.total = offset, size, total
        self.reset_seed, self.threads, self.task_kwargs = reset_seed, threads, task_kwargs
        self.replan_every, self.condition_on = replan_every, condition_on

    def __call__(self) -> EpisodicEnv | ReplanningEnv:
        torch.set_num_threads(self.threads)
        kwargs = dict(self.task_kwargs)
        if _accepts(self.task_factory, "num_threads") and kwargs.get("num_threads") is None:
            kwargs["num_threads"] = self.threads
        if not _accepts(self.task_factory, "shard"):
            raise ValueError(f"{self.task_factory!r} takes no shard=(offset, total), so its episodes cannot be "
                             "split over workers; use collector=local")
        task = self.task_factory(batch_size=[self.size], shard=(self.offset, self.total), **kwargs)
        if not check_task(task).shardable:
            raise ValueError(f"{type(task).__name__} takes shard= but does not declare capabilities.shardable "
                             "(tasks.protocol.Shardable), so its shards' resets need not add up to the whole batch; "
                             "use collector=local")
        if self.replan_every is not None:
            return ReplanningEnv(task, self.mp, self.replan_every, self.condition_on, reset_seed=self.reset_seed,
                                 weight_maps=self.weight_map)
        return EpisodicEnv(task, self.mp, reset_seed=self.reset_seed, weight_map=self.weight_map)


def _accepts(factory, name: str) -> bool:
    try:
        return name in parameters(factory)
    except (TypeError, ValueError):
        return False


def _describe_exit(exitcode: int | None) -> str:
    """A process's ``exitcode`` in words: ``killed by signal SIGKILL``, ``exited with code 1``."""
    if exitcode is None:
        return "still running"
    if exitcode < 0:
        try:
            return f"killed by signal {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"killed by signal {-exitcode}"
    return f"exited with code {exitcode}"


def _dead_workers(procs) -> list[str]:
    """``worker i (PID p, killed by signal SIGKILL)`` for each of ``procs`` that has ended. Processes
    already closed (``Process.close``: TorchRL closes the survivors when it finds a dead worker)
    are skipped: their PID and exit code are gone, and they are not the ones that failed."""
    dead = []
    for i, proc in enumerate(procs):
        try:
            if proc.is_alive():
                continue
            dead.append(f"worker {i} (PID {proc.pid}, {_describe_exit(proc.exitcode)})")
        except ValueError:  # a closed Process object
            continue
    return dead


class _WatchedMultiSyncCollector(MultiSyncCollector):
    """TorchRL's ``MultiSyncCollector`` that fails with :class:`CollectorError` when a worker process
    dies, rather than hanging or raising a message without the worker's PID and signal.

    Why a subclass: TorchRL 0.15's ``MultiProcessWeightSyncScheme.send`` waits for every worker's
    acknowledgment with ``queue.get()`` and no timeout (the scheme takes no timeout option), so
    ``update_policy_weights_`` never returns once a worker is gone. Here it runs in a helper thread
    while this thread watches the workers' processes (``self.procs``). The collection itself
    (``iterator``) already checks the processes every second; its error is reworded here to name
    the dead worker."""

    def __init__(self, *args, worker_timeout: float = WORKER_TIMEOUT_S, **kwargs):
        if isinstance(worker_timeout, bool) or not isinstance(worker_timeout, (int, float)) \
                or not 0 < worker_timeout < math.inf:
            raise ValueError(f"worker_timeout must be a positive, finite number of seconds (default "
                             f"{WORKER_TIMEOUT_S:g}), got {worker_timeout!r}")
        self.worker_timeout = float(worker_timeout)
        super().__init__(*args, **kwargs)

    def _raise_if_dead(self, doing: str, cause: BaseException | None = None) -> None:
        dead = _dead_workers(getattr(self, "procs", ()))
        if dead:
            raise CollectorError(f"collector=multiprocess lost {', '.join(dead)} while {doing}") from cause

    def update_policy_weights_(self, policy_or_weights=None, *, worker_ids=None, **kwargs) -> None:
        """TorchRL's update, failing with :class:`CollectorError` once a worker is dead or when the
        workers have not acknowledged the weights within ``worker_timeout`` seconds."""
        doing = "sending the policy weights"
        self._raise_if_dead(doing)
        outcome: list[BaseException] = []
        done = threading.Event()

        def send() -> None:
            try:
                super(_WatchedMultiSyncCollector, self).update_policy_weights_(
                    policy_or_weights, worker_ids=worker_ids, **kwargs)
            except BaseException as err:  # handed to the caller's thread below
                outcome.append(err)
            finally:
                done.set()

        # daemon: after a failure the thread stays blocked on the dead worker's acknowledgment
        # queue (TorchRL offers no way to cancel that get), and must not keep the process alive
        threading.Thread(target=send, name="erl-weight-sync", daemon=True).start()
        deadline = time.monotonic() + self.worker_timeout
        while not done.wait(_POLL_S):
            self._raise_if_dead(doing)
            if time.monotonic() > deadline:
                pids = ", ".join(f"worker {i} (PID {p.pid})" for i, p in enumerate(self.procs))
                raise CollectorError(
                    f"collector=multiprocess: the workers did not all acknowledge the policy weights within "
                    f"worker_timeout={self.worker_timeout:g} s ({pids} all alive); one of them is stuck")
        if outcome:
            self._raise_if_dead(doing, cause=outcome[0])
            raise outcome[0]

    def iterator(self):
        """TorchRL's batches; a worker found dead while collecting raises :class:`CollectorError`."""
        try:
            yield from super().iterator()
        except Exception as err:
            self._raise_if_dead("collecting a batch", cause=err)
            raise


@contextlib.contextmanager
def _workers_at_this_priority():
    """Ray starts its workers 15 nice levels below the process that starts the cluster (the raylet reads
    ``RAY_worker_niceness`` when it starts), as for background work; erl's workers are the collection
    the trainer waits on, so they keep its priority. A ``RAY_worker_niceness`` set by the user is kept."""
    key = "RAY_worker_niceness"
    if key in os.environ:
        yield
        return
    os.environ[key] = "0"
    try:
        yield
    finally:
        os.environ.pop(key, None)


def _init_local_ray(num_cpus: int, bind: str) -> bool:
    """Start a local Ray cluster whose processes listen on ``bind``: ``127.0.0.1`` or ``0.0.0.0``;
    returns whether it started one (False: this process had already joined a Ray runtime, which
    is used as it is and left running).

    With the node IP ``127.0.0.1`` Ray binds its gRPC servers (GCS, raylet and object manager, every
    core worker, the driver's too) and the runtime-env agent to loopback; with any other node IP it
    binds them to every interface, so ``0.0.0.0`` is the only other choice. No dashboard is started.
    The policy weights travel over these connections too (:mod:`erl.collect.ray_weights`), so nothing
    else listens.
    """
    import ray
    from ray._private import ray_constants

    if bind not in ("127.0.0.1", "0.0.0.0"):
        raise ValueError(f"collector.bind must be 127.0.0.1 (this machine only) or 0.0.0.0 (every interface): "
                         f"Ray listens on loopback or on every interface, nothing in between; got {bind!r}")
    if ray.is_initialized():
        return False
    if bind == "0.0.0.0":
        with _workers_at_this_priority():
            ray.init(num_cpus=num_cpus, include_dashboard=False)
        return True
    # ray.init replaces a loopback _node_ip_address by this machine's routable IP unless Ray runs as a
    # single-machine cluster (ENABLE_RAY_CLUSTER false, what RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 sets,
    # but only when ray is first imported); Ray has no public switch for it
    enabled = getattr(ray_constants, "ENABLE_RAY_CLUSTER", True)
    ray_constants.ENABLE_RAY_CLUSTER = False
    try:
        with _workers_at_this_priority():
            ray.init(num_cpus=num_cpus, include_dashboard=False, _node_ip_address="127.0.0.1")
    finally:
        ray_constants.ENABLE_RAY_CLUSTER = enabled
    node_ip = ray.util.get_node_ip_address()
    if node_ip != "127.0.0.1":  # a Ray release that resolves loopback differently: refuse, never expose
        ray.shutdown()
        raise RuntimeError(f"Ray {ray.__version__} started its local cluster on {node_ip}, not 127.0.0.1, so its "
                           "ports would be open to the network; set collector.bind=0.0.0.0 to accept that")
    return True


#: the Ray collectors whose local cluster make_collector started (kept here, not as an attribute on
#: TorchRL's collector object; weak, so a collector that is dropped leaves no entry)
_STARTED_RAY: weakref.WeakSet = weakref.WeakSet()


def make_collector(kind: str, sampler, *, env: EpisodicEnv | None = None, shards: list[ShardFactory] | None = None,
                   policy_device=None, address: str | None = None, threads_per_worker: int = 1,
                   frames_per_batch: int | None = None, steps_per_episode: int = 1,
                   worker_timeout: float = WORKER_TIMEOUT_S, bind: str = "127.0.0.1"):
    """A TorchRL collector of one batch per iteration (``total_frames=-1``: it runs until shut down).

    Args:
        kind: ``local`` (``env``, in this process), ``multiprocess`` or ``ray`` (``shards``).
        sampler: the actor (:class:`erl.nets.policy.WeightSampler`); workers get copies, kept current
            with :func:`sync_weights`.
        env: the episodic env of ``local``.
        shards: the workers' env factories of ``multiprocess`` and ``ray``, one per worker.
        policy_device: where the local collector's sampler runs; workers sample on their CPU (the
            update may run on a GPU: :func:`sync_weights` sends them CPU copies).
        address: ray only: an existing cluster; None joins the Ray runtime this process has already
            started (``ray.init`` by the caller, left running after the run), else starts a local one
            of ``len(shards)`` workers, which :func:`close_collector` stops.
        bind: ray only: where a local cluster listens, ``127.0.0.1`` (this machine only) or ``0.0.0.0``
            (every interface, which exposes its ports to the network; see :func:`_init_local_ray`).
        threads_per_worker: torch threads (and Ray CPUs) of each worker.
        frames_per_batch: local only: steps of ``env`` per batch (default: ``steps_per_episode`` per
            episode).
        steps_per_episode: steps of the env per episode: 1, or the ``K`` decisions of a
            :class:`erl.collect.replanning_env.ReplanningEnv` (shards: their factories' ``replan_every``).
        worker_timeout: multiprocess only: seconds the workers get to acknowledge the policy weights
            (:func:`sync_weights`) before :class:`CollectorError`; a dead worker fails at once.
    """
    if kind not in KINDS:
        raise ValueError(f"collector.kind must be one of {KINDS}, got {kind!r}")
    if kind == "local":
        if env is None:
            raise ValueError("collector=local needs the episodic env")
        frames = frames_per_batch or env.batch_size[0] * steps_per_episode
        return Collector(env, sampler, frames_per_batch=frames, total_frames=-1,
                         policy_device=policy_device,
                         env_device=env.device, auto_register_policy_transforms=False)
    if not shards:
        raise ValueError(f"collector={kind} needs the shard factories")
    frames = [s.size * steps_per_episode for s in shards]
    if kind == "multiprocess":
        # copies of the weights through queues (MultiProcessWeightSyncScheme): with TorchRL's default,
        # shared memory, the workers' normaliser updates would add up in the trainer's policy
        return _WatchedMultiSyncCollector(shards, sampler, weight_sync_schemes={"policy": MultiProcessWeightSyncScheme()},
                                          frames_per_batch=frames, total_frames=-1, cat_results=0,
                                          policy_device="cpu", env_device="cpu", num_threads=1,
                                          num_sub_threads=threads_per_worker, auto_register_policy_transforms=False,
                                          worker_timeout=worker_timeout)
    try:
        from torchrl.collectors.distributed import RayCollector
        import ray  # noqa: F401
    except ImportError as err:
        raise ImportError("collector=ray needs Ray: pip install 'erl[ray]'") from err
    if len(set(frames)) > 1:  # RayCollector stacks its collectors' batches
        episodes = sum(s.size for s in shards)
        raise ValueError(f"collector=ray needs the batch's {episodes} episodes to split evenly over "
                         f"collector.workers={len(frames)}; choose a divisor of {episodes}")
    # RayCollector then joins this cluster; one this process had joined before stays up after the run
    started = not address and _init_local_ray(len(shards) * threads_per_worker, bind)
    init = {"address": address} if address else {}
    # total_frames: RayCollector stops at it (it takes no -1); erl.train stops by its iterations
    # the weights through Ray's object store: TorchRL's default, RayWeightSyncScheme, would listen on every
    # interface with a torch.distributed TCPStore and Gloo (see erl.collect.ray_weights)
    collector = RayCollector(shards, sampler, frames_per_batch=sum(frames), total_frames=2**62,
                             num_collectors=len(shards), sync=True, ray_init_config=init, policy_device="cpu",
                             weight_sync_schemes={"policy": RayObjectStoreWeightSyncScheme()},
                             remote_configs={"num_cpus": threads_per_worker},
                             collector_kwargs=[{"frames_per_batch": f, "auto_register_policy_transforms": False}
                                               for f in frames])
    if started:
        _STARTED_RAY.add(collector)  # close_collector then stops the local cluster
    return collector


def close_collector(collector) -> None:
    """Shut the collector's workers down (after a failure too), and a local Ray cluster it started."""
    try:
        collector.shutdown()
    finally:
        if collector in _STARTED_RAY:
            _STARTED_RAY.discard(collector)
            import ray

            ray.shutdown()


def sync_weights(collector, sampler) -> None:
    """Send the sampler's parameters and buffers (the policy's normaliser) to the workers; a lost
    ``multiprocess`` worker raises :class:`CollectorError` (see :class:`_WatchedMultiSyncCollector`)."""
    if isinstance(collector, Collector):
        return  # the local collector runs this very sampler
    collector.update_policy_weights_(TensorDict.from_module(sampler).cpu())
