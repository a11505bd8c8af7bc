"""Every task (each conf/task config's target, each entry of tasks.TASKS) conforms to
tasks.protocol.EpisodicTask, and each capability it declares is there with the documented types and
shapes; a task that lacks a member is refused with a message naming it."""

import copy
import functools
import math
from importlib import import_module
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

import tasks
from tasks.protocol import (CAPABILITY_PROTOCOLS, EPISODE_KEYS, EpisodicTask, TaskCapabilities, check_task,
                            protocol_members)

ROOT = Path(__file__).resolve().parents[2]
TASK_CONFIGS = sorted(p.stem for p in (ROOT / "conf" / "task").glob("*.yaml"))
N = 3


@functools.cache
def _task_configs() -> dict[str, dict]:
    """Every conf/task config's task node, composed once (composing is the slow part of these tests)."""
    import erl.run.config  # noqa: F401  (registers the schemas the task configs extend)

    with initialize_config_dir(version_base="1.3", config_dir=str(ROOT / "conf")):
        return {name: OmegaConf.to_container(compose("config", overrides=[f"task={name}"]).task, resolve=True)
                for name in TASK_CONFIGS}


def _task_config(name: str) -> dict:
    return copy.deepcopy(_task_configs()[name])


def _class(target: str) -> type:
    module, _, name = target.rpartition(".")
    return getattr(import_module(module), name)


def _registered() -> dict[str, type]:
    return {name: getattr(tasks, name) for name in tasks.TASKS}


# ---------------------------------------------------------------------- discovery
@pytest.mark.parametrize("name", TASK_CONFIGS)
def test_every_task_config_targets_a_registered_task(name):
    cls = _class(_task_config(name)["_target_"])
    assert cls in _registered().values(), f"conf/task/{name}.yaml targets {cls}, which tasks.TASKS does not name"


def test_registry_names_the_classes():
    for name, cls in _registered().items():
        assert cls.__name__ == name and isinstance(cls, type)
        assert isinstance(cls.capabilities, TaskCapabilities), name


# ---------------------------------------------------------------------- conformance
def _build(name: str, **kwargs):
    cfg = _task_config(name)
    cls = _class(cfg.pop("_target_"))
    return cls(batch_size=[N], seed=0, **cfg, **kwargs)


@pytest.fixture(scope="module", params=TASK_CONFIGS)
def task(request):
    env = _build(request.param)
    env.reset()
    yield env
    env.close()


def test_task_is_an_episodic_task(task):
    assert isinstance(task, EpisodicTask)
    caps = check_task(task)
    assert caps is type(task).capabilities  # a declaration of the class, not of one instance
    T, D = task.num_steps, task.num_dof
    for name in ("num_dof", "num_steps", "context_dim", "obs_dim"):
        value = getattr(task, name)
        assert isinstance(value, int) and value >= 1, (name, value)
    assert task.batch_size == torch.Size([N])
    assert task.dt > 0 and math.isclose(task.duration, T * task.dt, rel_tol=1e-9)
    assert task.control_times.shape == (T,)
    expected = task.dt * torch.arange(1, T + 1, dtype=torch.float64)
    torch.testing.assert_close(task.control_times.double(), expected, rtol=0, atol=1e-5)


def test_reset_and_episode_spec_have_the_documented_shapes(task):
    task.set_seed(1)
    td = task.reset()
    D, C, O, T = task.num_dof, task.context_dim, task.obs_dim, task.num_steps
    assert td["context"].shape == (N, C) and td["observation"].shape == (N, O)
    assert td["init_pos"].shape == (N, D) and td["init_vel"].shape == (N, D)
    spec = task.episode_spec()
    assert set(EPISODE_KEYS) <= set(spec), sorted(set(EPISODE_KEYS) - set(spec))
    documented = {"observation": (T + 1, O), "reward": (T,), "done": (T,), "pos": (T + 1, D), "vel": (T + 1, D),
                  "pos_des": (T, D), "vel_des": (T, D), "episode_return": (), "success": (), "unstable": (),
                  "context": (C,)}
    for key, shape in documented.items():
        assert tuple(spec[key][0]) == shape, (key, spec[key], shape)
    for key in ("done", "success", "unstable"):
        assert spec[key][1] == torch.bool, key


def test_declared_joint_limits_are_num_dof_positive_values(task):
    caps = task.capabilities
    for flag, attr in (("joint_vel_limits", "joint_vel_limits"), ("joint_acc_limits", "joint_acc_limits")):
        if not getattr(caps, flag):
            continue
        limits = getattr(task, attr)
        assert len(limits) == task.num_dof, (attr, limits)
        assert all(isinstance(v, float) and math.isfinite(v) and v > 0 for v in limits), (attr, limits)


def test_declared_sharding_holds_its_rows_of_the_whole_batch(request, task):
    if not task.capabilities.shardable:
        pytest.skip(f"{type(task).__name__} does not declare shardable")
    name = request.node.callspec.params["task"]
    whole = _build(name)
    part = _build(name, shard=(1, N + 2))
    whole_of_five = _build(name, shard=(0, N + 2))
    try:
        assert (whole.episode_offset, whole.episodes_total) == (0, N)
        assert (part.episode_offset, part.episodes_total) == (1, N + 2)
        whole.set_seed(3)
        whole.reset()
        assert whole.batch_contexts.shape == (N, whole.context_dim)
        part.set_seed(3), whole_of_five.set_seed(3)
        ctx = part.reset()["context"]
        assert part.batch_contexts.shape == (N + 2, part.context_dim)
        torch.testing.assert_close(part.batch_contexts[1:1 + N], ctx, rtol=0, atol=0)
        torch.testing.assert_close(whole_of_five.reset()["context"], part.batch_contexts[:N], rtol=0, atol=0)
    finally:
        for env in (whole, part, whole_of_five):
            env.close()


def test_declared_step_api_and_summaries(task):
    caps = task.capabilities
    if not caps.replannable and not caps.step_summaries:
        pytest.skip(f"{type(task).__name__} declares neither replannable nor step_summaries")
    task.reset()
    spec = task.episode_spec()
    if caps.replannable:
        assert isinstance(task.action_mode, str)
        q, v = task.joint_state()
        assert q.shape == (N, task.num_dof) and v.shape == (N, task.num_dof)
        success = task.success()
        assert success.shape == (N,) and success.dtype == torch.bool
    if caps.step_summaries:
        keys = task.summary_keys
        assert isinstance(keys, tuple) and keys, keys
        assert all(k in spec and tuple(spec[k][0]) == () for k in keys), (keys, {k: spec.get(k) for k in keys})
        summary = task.episode_summary()
        assert set(summary) == set(keys)
        assert all(v.shape == (N,) for v in summary.values())


def test_declared_rendering_names_keys_of_the_episode(task):
    caps = task.capabilities
    spec = task.episode_spec()
    task.reset()
    if caps.renderable:
        from erl.logging.episode import check_render_spec  # the loggers' own validation of a render_spec

        render = check_render_spec(task.render_spec)
        named = {k for section in render.values() for entry in section.values()
                 for k in (entry.values() if isinstance(entry, dict) else [entry]) if isinstance(k, str)}
        assert named <= set(spec), sorted(named - set(spec))
        for part in (task.render_state(), task.render_static()):
            assert all(k in spec and v.shape[0] == N for k, v in part.items()), {k: v.shape for k, v in part.items()}
    if caps.bodies:
        names = task.body_names
        assert names and all(isinstance(b, str) for b in names)
        assert spec["body_pos"][0][1] == len(names) and spec["body_quat"][0][1] == len(names)
        geoms = task.render_geoms()
        assert geoms and all(g["body"] in names for g in geoms), {g["body"] for g in geoms} - set(names)


# ---------------------------------------------------------------------- refusals
class _Dummy:
    """A minimal conforming task (no torch work): the broken variants below each lack one member."""

    capabilities = TaskCapabilities()
    batch_size, device = torch.Size([2]), torch.device("cpu")
    num_dof, num_steps, dt, duration, context_dim, obs_dim = 1, 2, 0.5, 1.0, 1, 1
    control_times = torch.tensor([0.5, 1.0])

    def reset(self, tensordict=None, **kwargs): ...

    def set_seed(self, seed, *args, **kwargs): ...

    def run_episodes(self, pos_des, vel_des): ...

    def episode_spec(self):
        return {}


def test_dummy_task_conforms():
    assert isinstance(_Dummy(), EpisodicTask)
    assert check_task(_Dummy()) == TaskCapabilities()


@pytest.mark.parametrize("member", protocol_members(EpisodicTask))
def test_a_task_without_a_required_member_is_refused(member):
    broken = type(f"No_{member}", (), {k: v for k, v in vars(_Dummy).items() if k != member})()
    assert not isinstance(broken, EpisodicTask)
    with pytest.raises(TypeError, match=rf"No_{member} is not an episodic task: it lacks \['{member}'\]"):
        check_task(broken)


def test_an_episodic_env_refuses_a_task_without_run_episodes():
    from erl.collect.episodic_env import EpisodicEnv
    from mp import BMP

    broken = type("NoRun", (), {k: v for k, v in vars(_Dummy).items() if k != "run_episodes"})
    with pytest.raises(TypeError, match=r"NoRun is not an episodic task: it lacks \['run_episodes'\]"):
        EpisodicEnv(broken(), BMP(num_dof=1, duration=1.0, num_basis=5))


@pytest.mark.parametrize("flag", sorted(CAPABILITY_PROTOCOLS))
def test_a_declared_capability_without_its_members_is_refused(flag):
    members = protocol_members(CAPABILITY_PROTOCOLS[flag])
    assert members, flag
    claims = type(f"Claims_{flag}", (_Dummy,), {"capabilities": TaskCapabilities(**{flag: True})})
    with pytest.raises(TypeError, match=rf"Claims_{flag} declares {flag}=True but lacks \[.*'{members[0]}'"):
        check_task(claims())


def test_capabilities_must_be_declared_as_task_capabilities():
    loose = type("Loose", (_Dummy,), {"capabilities": {"shardable": True}})
    with pytest.raises(TypeError, match=r"Loose.capabilities must be a tasks.protocol.TaskCapabilities"):
        check_task(loose())
    with pytest.raises(TypeError, match=r"TaskCapabilities.shardable must be a bool, got 'yes'"):
        TaskCapabilities(shardable="yes")
