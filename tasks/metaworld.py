"""Meta-World MT1 tasks as a batched episodic TorchRL env (end-effector and gripper MPs).

Each of the ``N`` episodes is one ``metaworld`` Sawyer env, stepped in a loop in this process
(Meta-World computes rewards and contact tests in Python under the GIL, most of a step's cost, so
threads would gain little; ``collector=multiprocess`` splits a batch over processes).

Goals (``goals=``): with ``"variants"`` (the default) a full reset draws, per episode and seeded,
one of the 50 goal variants of MT1 (``metaworld.MT1``'s ``train_tasks``: object and goal positions)
and resets that env to it. With ``"uniform"`` every reset draws its positions afresh, uniformly over
the task's reset space, as the papers' Meta-World envs do: fancy_gym's ``make_metaworld``
(``fancy_gym/meta/metaworld_adapter.py``) builds the goal-observable env with
``_freeze_rand_vec = False`` and ``seeded_rand_vec = True``, so that each ``reset`` samples a new
``rand_vec`` from the env's own generator (with the task's own rejection of too-close positions).
Here each episode's generator is seeded per reset from this task's seed, so that a batch's draw is
reproducible and the same however it is sharded. The positions follow from a draw only through the
task's reset (its rejection loop, its settling steps), so a shard finds the other shards' contexts
(``batch_contexts``) by resetting one spare env to each of their draws: one reset more per episode of
the other shards, against the 400 steps of an episode.

The MP plans ``D = 4`` DoFs: the mocap (end-effector) position ``xyz`` in m and the gripper
command. Tracking, per control step ``t``:

.. math::
    a_t = \\operatorname{clip}\\big([(x^{des}_t - x^{mocap}_t) / s,\\; g^{des}_t], -1, 1\\big),

where ``s = env.action_scale = 1/100``: Meta-World moves the mocap by ``s * a`` (at most 1 cm per
step) and clips it to its mocap bounds, so dividing the position error by ``s`` makes the mocap
land on the desired position whenever the error is below 1 cm and the position inside those bounds.
The desired velocity is not used. This is what fancy_gym's Meta-World MP wrapper computes
(``MetaWorldController``: ``[des_xyz - cur_xyz, des_gripper]``, clipped to the action space, no
velocity term) with its ``current_pos = mocap_pos / action_scale``: it plans in units of ``s``
(cm), we plan in m and divide the error. (TCE's fork of fancy_gym compares the desired position with ``mocap_pos`` in m
without the division, so there the mocap moves only 1% of the error per step.)

Start: ``init_pos = [mocap_pos, q_r_close]`` (the mocap, welded to the hand, and the right finger's
joint position, as fancy_gym's ``current_pos``), ``init_vel = 0``.

Context: the positions the task varies among its goal variants, read from the 39-entry
observation at reset: of the hand ``obs[0:3]``, the main object ``obs[4:7]``, the second object
``obs[11:14]`` and the goal ``obs[36:39]``, each 3-vector kept when it differs between the 50
variants (reach, push and most others: object and goal, 6 entries; plate-slide, assembly: the goal;
hammer, bin-picking, sweep-into: the object, as fancy_gym's per-task context masks have them; handle
and door-lock tasks also the hand, which the object moves at reset). With ``context="observation"``:
the whole 39-entry observation at reset, as TCE_RL's policy reads it (its temporal-correlated
sampler passes the TCE wrapper's observation, which applies no context mask, less the desired
position and velocity it appends; the start time it also appends is 0 at every reset, an input that
moves no layer's output, so it is left out).

Success (``success_at="last"``, the default): ``info["success"]`` of the episode's last step, as
TCE counts it (TCE_RL's samplers read ``info["success"][-1]`` of each episode's step infos, and
fancy_gym's MP wrapper steps every episode to its end); ``success_at="any"``: at any step.
``success_any`` (any step) comes with every episode.
Reward: Meta-World's per-step reward (0..10); the episode return is their sum.

Drawn (``capabilities.bodies``): the geoms MuJoCo's viewer shows by default (groups 0-2, not
transparent): the Sawyer's links and the task's objects, meshes coarsened on
:data:`MESH_CELL` cells (:func:`tasks.geoms.render_geoms`), in the frames of the bodies that carry
them, whose poses ``run_episodes`` returns per state as MuJoCo leaves them after each step (the
stage Meta-World's observation reads too).

Meta-World 3.1.1 writes 11 weld parameters into ``eq_data`` (MuJoCo 3.3's ``mjNEQDATA``); our
MuJoCo (4.x) has 12, so construction fails there. The envs here override
``reset_mocap_welds`` to write the first 11 of the 12 entries with the same values.

Examples:
    >>> env = MetaWorldEnv("reach-v3", batch_size=[2], seed=0)           # doctest: +SKIP
    >>> td = env.reset()                                                  # doctest: +SKIP
    >>> pos = td["init_pos"][:, None].expand(2, env.num_steps, 4)         # doctest: +SKIP
    >>> env.run_episodes(pos, torch.zeros_like(pos))["reward"].shape      # doctest: +SKIP
    torch.Size([2, 400])

References:
    Yu et al., "Meta-World: A Benchmark and Evaluation for Multi-Task and Meta Reinforcement
    Learning", CoRL 2019. Otto et al., "Deep Black-Box Reinforcement Learning with Movement
    Primitives" (BBRL), CoRL 2022. Li et al., "Open the Black Box: Step-based Policy Updates for
    Temporally-Correlated Episodic Reinforcement Learning" (TCE), ICLR 2024.
"""

from __future__ import annotations

import functools
import math

import mujoco
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Composite, Unbounded
from torchrl.envs import EnvBase

from tasks.geoms import body_label, drawable_geoms, render_geoms, visible_in_viewer
from tasks.protocol import TaskCapabilities
from tasks.sharding import check_shard
from tasks.specs import start_spec

__all__ = ["MetaWorldEnv", "mt1_names", "weld_fixed_class"]

NUM_DOF = 4  # mocap xyz + gripper
OBS_DIM = 39
#: the policy inputs the task may give as its context (``context=``; see the module docstring)
CONTEXTS = ("mask", "observation")
#: how resets pick the object and goal positions (``goals=``; see the module docstring)
GOALS = ("variants", "uniform")
#: observation slices of the positions a goal variant may change (hand, object 1, object 2, goal)
_CONTEXT_CANDIDATES = ((0, 3), (4, 7), (11, 14), (36, 39))
_VARIES_TOL = 1e-6  # m: below this spread over the variants a position counts as fixed
#: MuJoCo 3.3's weld parameters as Meta-World writes them: anchor (3), relpose (7: pos 3,
#: quat -1,0,0,0), torquescale 5
_WELD_DATA = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 5.0])
#: m: the vertex-clustering cell of the drawn meshes. The Sawyer's 12 link meshes have 46 k vertices
#: (about 1.3 MB per logged episode in rerun, more as MCAP's JSON); on 2 cm cells they keep about 2.7 k
#: (about 0.1 MB) and the links' outlines, a level of detail meant for seeing what an episode did
MESH_CELL = 0.02


def _env_dict():
    """``metaworld.env_dict``, imported on first use: metaworld is installed apart from erl's
    dependencies (it pins an older MuJoCo), and erl's config schemas read this module's signatures."""
    try:
        import metaworld.env_dict
    except ImportError as e:
        raise ImportError("the Meta-World tasks need metaworld 3.1.1, installed without its MuJoCo pin: "
                          "scripts/install.sh, or pip install --no-deps metaworld==3.1.1 'gymnasium>=1.1' imageio"
                          ) from e
    return metaworld.env_dict


def mt1_names() -> tuple[str, ...]:
    """The 50 MT1 task names (``metaworld.MT1.ENV_NAMES``)."""
    return tuple(_env_dict().ALL_V3_ENVIRONMENTS)


def _reset_mocap_welds(self) -> None:
    """Meta-World's ``SawyerMocapBase.reset_mocap_welds`` for any ``mjNEQDATA >= 11``: the same 11
    values; the entry MuJoCo added after them keeps the value the model compiled with (1)."""
    if self.model.nmocap > 0 and self.model.eq_data is not None:
        for i in range(self.model.eq_data.shape[0]):
            if self.model.eq_type[i] == mujoco.mjtEq.mjEQ_WELD:
                self.model.eq_data[i, : _WELD_DATA.size] = _WELD_DATA


@functools.cache
def weld_fixed_class(env_name: str) -> type:
    """The Meta-World env class of ``env_name`` with :func:`_reset_mocap_welds`.

    The class is a module attribute (``tasks.metaworld.<Name>``) because Meta-World's tasks pickle
    their env class by name.
    """
    base = _env_dict().ALL_V3_ENVIRONMENTS[_check_name(env_name)]
    name = f"WeldFixed{base.__name__}"
    cls = type(name, (base,), {"reset_mocap_welds": _reset_mocap_welds, "__module__": __name__})
    cls.__qualname__ = name
    globals()[name] = cls
    return cls


def __getattr__(name: str):
    """``WeldFixed<Class>`` on first use, so that pickled tasks load in a process that has not built it."""
    if name.startswith("WeldFixed"):
        for env_name, cls in _env_dict().ALL_V3_ENVIRONMENTS.items():
            if f"WeldFixed{cls.__name__}" == name:
                return weld_fixed_class(env_name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _check_name(env_name: str) -> str:
    names = mt1_names()
    if env_name not in names:
        raise ValueError(f"env_name={env_name!r} is not a Meta-World MT1 task; the {len(names)} MT1 tasks are: "
                         f"{', '.join(sorted(names))}")
    return env_name


@functools.cache
def _mt1_tasks(env_name: str, variants_seed: int) -> tuple:
    """The 50 goal variants of MT1 ``env_name`` as ``metaworld.MT1(env_name, seed=variants_seed)``
    draws them, built from the weld-fixed class (``metaworld.MT1`` itself constructs the original
    class, which fails on our MuJoCo, so its task maker is called with ours)."""
    from metaworld import _MT_OVERRIDE, _make_tasks  # the body of metaworld.MT1.__init__

    cls = weld_fixed_class(env_name)
    return tuple(_make_tasks({env_name: cls}, {env_name: _env_dict().ML1_ARGS_KWARGS[env_name]}, _MT_OVERRIDE,
                             seed=variants_seed))


@functools.cache
def _variant_observations(env_name: str, variants_seed: int) -> np.ndarray:
    """``[50, 39]``: the reset observation of each goal variant (read-only)."""
    env = weld_fixed_class(env_name)()
    obs = np.stack([MetaWorldEnv._reset_one(env, task) for task in _mt1_tasks(env_name, variants_seed)])
    env.close()
    obs.flags.writeable = False
    return obs


class MetaWorldEnv(EnvBase):
    """A batch of Meta-World MT1 episodes of one task; see the module docstring.

    Args:
        env_name: an MT1 task, e.g. ``"reach-v3"`` (:func:`mt1_names`).
        batch_size: ``[N]`` number of parallel episodes.
        duration: episode length in s, a multiple of ``dt`` of at most 500 steps (Meta-World's horizon).
        variants_seed: seed of ``metaworld.MT1``'s 50 goal variants (the same for every episode drawn).
        goals: :data:`GOALS`: ``"variants"``, each episode one of the 50 variants; ``"uniform"``, fresh
            positions every reset (fancy_gym's sampling).
        success_at: ``"last"``: an episode succeeds when its last step does; ``"any"``: when any step does.
        seed: seed of the draw of a variant per episode.
        device: torch device of the outputs.
        shard: ``(offset, total)``: these ``N`` episodes are rows ``offset ..`` of a batch of
            ``total`` (see :mod:`tasks.sharding`).
        context: :data:`CONTEXTS`: ``"mask"``, the positions the variants vary; ``"observation"``,
            the whole reset observation (TCE_RL's policy input).
    """

    #: what erl may use beyond tasks.protocol.EpisodicTask: no joint limits (the MP plans the mocap
    #: and the gripper); the loggers draw the arm's and the objects' bodies
    capabilities = TaskCapabilities(shardable=True, replannable=True, renderable=True, bodies=True,
                                    step_summaries=True)
    #: ``step``'s action is the desired ``[pos, vel]`` of the next control step; the mocap tracks the
    #: position (the reference wrapper's controller has no velocity term)
    action_mode = "pd"

    def __init__(self, env_name: str = "reach-v3", batch_size=(1,), duration: float = 5.0,
                 variants_seed: int = 0, success_at: str = "last", seed: int | None = 0, device="cpu",
                 shard: tuple[int, int] | None = None, context: str = "mask", goals: str = "variants"):
        _check_name(env_name)
        if context not in CONTEXTS:
            raise ValueError(f"context must be one of {list(CONTEXTS)}, got {context!r}")
        if goals not in GOALS:
            raise ValueError(f"goals must be one of {list(GOALS)}, got {goals!r}")
        self.context, self.goals = context, goals
        if success_at not in ("last", "any"):
            raise ValueError(f"success_at must be 'last' or 'any', got {success_at!r}")
        self.success_at = success_at
        batch_size = torch.Size([batch_size] if isinstance(batch_size, int) else batch_size)
        if len(batch_size) != 1 or batch_size[0] < 1:
            raise ValueError(f"batch_size must be [N] with N >= 1, got {list(batch_size)}")
        super().__init__(device=device, batch_size=batch_size)
        self.env_name = env_name
        self.num_envs = n = batch_size[0]
        self.episode_offset, self.episodes_total = check_shard(shard, n)
        self.variants = _mt1_tasks(env_name, int(variants_seed))
        cls = weld_fixed_class(env_name)
        self.envs = [cls() for _ in range(n)]
        if goals == "uniform":  # MT1's task data (full observability, a task's own settings), then fresh draws
            for env in self.envs:
                env.set_task(self.variants[0])
        self._probe = None  # a sharded uniform reset's env for the other shards' contexts (built on first use)
        first = self.envs[0]
        self.dt = float(first.dt)  # MuJoCo timestep x frame_skip: 0.0125 s
        self.action_scale = float(first.action_scale)
        num_steps = int(round(duration / self.dt))
        if abs(num_steps * self.dt - duration) > 1e-9 or not 2 <= num_steps <= first.max_path_length:
            raise ValueError(f"duration ({duration} s) must be a multiple of dt ({self.dt} s) with 2 to "
                             f"{first.max_path_length} steps (Meta-World's horizon)")
        self.num_steps, self.duration, self.num_dof = num_steps, float(duration), NUM_DOF
        self.obs_dim = OBS_DIM
        self.control_times = self.dt * torch.arange(1, num_steps + 1, dtype=torch.float32, device=self.device)
        self._act_low = first.action_space.low.astype(np.float64)
        self._act_high = first.action_space.high.astype(np.float64)
        self._variant_obs = _variant_observations(env_name, int(variants_seed))  # [50, 39]
        model = first.model  # every env of the batch is built from the task's one asset
        self._visible = visible_in_viewer(model)
        drawn = sorted({int(model.geom_bodyid[g]) for g in drawable_geoms(model, self._visible, meshes=True)})
        #: the bodies that carry a drawn geom, whose poses run_episodes returns (body_pos / body_quat dim 2)
        self._body_ids = np.array(drawn, dtype=np.int64)
        self.body_names = [body_label(model, b) for b in drawn]
        self._geoms = None  # render_geoms(), built at its first call
        self._context_slices = self._varying_positions() if context == "mask" else ((0, OBS_DIM),)
        self.context_dim = sum(b - a for a, b in self._context_slices)
        self.rng = np.random.default_rng(0 if seed is None else int(seed))
        self._variant = np.zeros(n, dtype=np.int64)
        self._obs = np.zeros((n, OBS_DIM))
        self._init_pos = np.zeros((n, NUM_DOF))
        self._t = np.zeros(n, dtype=np.int64)
        self._succ_last = np.zeros(n, dtype=bool)
        self._succ_any = np.zeros(n, dtype=bool)
        self._unstable = np.zeros(n, dtype=bool)
        self.batch_contexts = torch.zeros(self.episodes_total, self.context_dim, device=self.device)
        self._make_specs()

    # ------------------------------------------------------------------ setup
    def _varying_positions(self) -> tuple[tuple[int, int], ...]:
        """The observation slices (of :data:`_CONTEXT_CANDIDATES`) that differ between the variants."""
        spread = self._variant_obs.max(0) - self._variant_obs.min(0)
        keep = tuple(s for s in _CONTEXT_CANDIDATES if spread[s[0]:s[1]].max() > _VARIES_TOL)
        if not keep:
            raise RuntimeError(f"{self.env_name}: no position in the observation differs between its goal variants")
        return keep

    def _make_specs(self) -> None:
        n, dev = self.num_envs, self.device
        self.observation_spec = start_spec(n, OBS_DIM, self.context_dim, NUM_DOF, dev)
        # step-wise action: desired position and velocity of the next control step (as the via-point task's)
        self.action_spec = Unbounded(shape=(n, 2 * NUM_DOF), device=dev)
        self.reward_spec = Unbounded(shape=(n, 1), device=dev)
        self.done_spec = Composite(
            done=Binary(shape=(n, 1), dtype=torch.bool, device=dev),
            terminated=Binary(shape=(n, 1), dtype=torch.bool, device=dev),
            truncated=Binary(shape=(n, 1), dtype=torch.bool, device=dev),
            shape=(n,), device=dev,
        )

    @staticmethod
    def _reset_one(env, task) -> np.ndarray:
        env.set_task(task)
        obs, _ = env.reset()
        return obs

    @staticmethod
    def _reset_fresh(env, seed: int) -> np.ndarray:
        """``env`` reset to positions its own generator draws, seeded with ``seed`` (``goals="uniform"``)."""
        env.seed(int(seed))
        env._freeze_rand_vec, env.seeded_rand_vec = False, True
        obs, _ = env.reset()
        return obs

    def _other_rows_obs(self, seeds: np.ndarray) -> np.ndarray:
        """``[total, 39]``: the reset observations of the whole batch's fresh draws ``seeds``, this
        shard's rows from its envs, the others' from a probe env reset to them."""
        obs = np.empty((self.episodes_total, OBS_DIM))
        lo, hi = self.episode_offset, self.episode_offset + self.num_envs
        obs[lo:hi] = self._obs
        others = [r for r in range(self.episodes_total) if not lo <= r < hi]
        if others and self._probe is None:
            self._probe = weld_fixed_class(self.env_name)()
            self._probe.set_task(self.variants[0])
        for r in others:
            obs[r] = self._reset_fresh(self._probe, seeds[r])
        return obs

    def _start_of(self, env) -> np.ndarray:
        return np.concatenate([env.data.mocap_pos[0], env.data.joint("r_close").qpos])

    # ------------------------------------------------------------------ TorchRL API
    def _set_seed(self, seed: int | None) -> None:
        self.rng = np.random.default_rng(0 if seed is None else int(seed))

    def _tensor(self, x, dtype=torch.float32) -> torch.Tensor:
        return torch.as_tensor(np.ascontiguousarray(x), dtype=dtype, device=self.device)

    def _context_of(self, obs: np.ndarray) -> np.ndarray:
        """``[..., context_dim]`` context entries of observations ``[..., 39]``."""
        return np.concatenate([obs[..., a:b] for a, b in self._context_slices], -1)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = np.ones(self.num_envs, dtype=bool)
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(self.num_envs).cpu().numpy().astype(bool)
        k = int(mask.sum())
        if self.episodes_total != self.num_envs and k not in (0, self.num_envs):
            raise ValueError(f"a shard (episodes {self.episode_offset}.. of {self.episodes_total}) resets all its "
                             f"{self.num_envs} episodes at once, got a mask of {k}")
        # a full reset draws the whole batch (variants, or the seeds of fresh draws) and keeps this shard's rows
        if self.goals == "variants":
            if k == self.num_envs:
                drawn = self.rng.integers(len(self.variants), size=self.episodes_total)
                self._variant = drawn[self.episode_offset:self.episode_offset + k].copy()
            elif k:
                self._variant[mask] = self.rng.integers(len(self.variants), size=k)
        else:
            self._variant[mask] = -1  # no variant: each episode's own draw
            if k == self.num_envs:
                seeds = self.rng.integers(2**63 - 1, size=self.episodes_total)
                own = seeds[self.episode_offset:self.episode_offset + k]
            else:
                own = np.zeros(self.num_envs, dtype=np.int64)
                own[mask] = self.rng.integers(2**63 - 1, size=k)
        for i in np.flatnonzero(mask):
            if self.goals == "variants":
                self._obs[i] = self._reset_one(self.envs[i], self.variants[self._variant[i]])
            else:
                self._obs[i] = self._reset_fresh(self.envs[i], own[i])
            self._init_pos[i] = self._start_of(self.envs[i])
        self._t[mask] = 0
        self._succ_last[mask] = self._succ_any[mask] = self._unstable[mask] = False
        if k == self.num_envs:  # the whole batch's contexts: those of its draws' reset observations
            whole = self._variant_obs[drawn] if self.goals == "variants" else self._other_rows_obs(seeds)
            self.batch_contexts = self._tensor(self._context_of(whole))
        n = self.num_envs
        return TensorDict({
            "observation": self._tensor(self._obs), "context": self._tensor(self._context_of(self._obs)),
            "init_pos": self._tensor(self._init_pos), "init_vel": torch.zeros(n, NUM_DOF, device=self.device),
            "done": torch.zeros(n, 1, dtype=torch.bool, device=self.device),
            "terminated": torch.zeros(n, 1, dtype=torch.bool, device=self.device),
            "truncated": torch.zeros(n, 1, dtype=torch.bool, device=self.device),
        }, batch_size=self.batch_size, device=self.device)

    def _action(self, env, pos_des: np.ndarray) -> np.ndarray:
        """The tracking action of the module docstring for one env and desired position ``[4]``."""
        # written out in place (not np.clip of a concatenation): this runs every control step, where
        # numpy's per-call overhead on 4 numbers is a measurable share of a Meta-World step
        a = np.empty(NUM_DOF)
        np.subtract(pos_des[:3], env.data.mocap_pos[0], out=a[:3])
        a[:3] /= self.action_scale
        a[3] = pos_des[3]
        return np.minimum(np.maximum(a, self._act_low, out=a), self._act_high, out=a)

    def _step_env(self, i: int, pos_des: np.ndarray, finite: bool | None = None) -> tuple[float, np.ndarray]:
        """One control step of env ``i`` towards ``pos_des`` ``[4]``: ``(reward, action)``; a
        non-finite request or state ends the episode as unstable (held, reward 0). ``finite``: whether
        ``pos_des`` is finite, where the caller checked a whole episode at once (None: checked here)."""
        env = self.envs[i]
        if not (np.isfinite(pos_des).all() if finite is None else finite):
            self._unstable[i] = True
            return 0.0, np.zeros(NUM_DOF)
        action = self._action(env, pos_des)
        obs, reward, _, _, info = env.step(action.astype(np.float32))
        # one reduction per array: a sum is NaN or ±inf where any entry is (or where finite entries
        # overflow float64, a state no less unstable); two isfinite-and-all calls per step were a
        # measurable share of a cheap Meta-World step
        if not (math.isfinite(reward) and math.isfinite(obs.sum()) and math.isfinite(env.data.qacc.sum())):
            self._unstable[i] = True
            return 0.0, action
        self._obs[i] = obs
        self._succ_last[i] = bool(info["success"])
        self._succ_any[i] |= self._succ_last[i]
        return float(reward), action

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        n = self.num_envs
        act = tensordict.get("action").detach().cpu().double().numpy()
        if act.shape != (n, 2 * NUM_DOF):
            raise ValueError(f"action must have shape [N, 2 * num_dof] = [{n}, {2 * NUM_DOF}] (desired position "
                             f"and velocity), got {list(act.shape)}")
        reward = np.zeros(n)
        for i in range(n):
            if self._t[i] < self.num_steps and not self._unstable[i]:
                reward[i], _ = self._step_env(i, act[i, :NUM_DOF])
                self._t[i] += 1
        terminated = self._unstable.copy()
        truncated = (self._t >= self.num_steps) & ~terminated
        return TensorDict({
            "observation": self._tensor(self._obs), "context": self._tensor(self._context_of(self._obs)),
            "init_pos": self._tensor(self._init_pos), "init_vel": torch.zeros(n, NUM_DOF, device=self.device),
            "reward": self._tensor(reward[:, None]),
            "done": self._tensor((terminated | truncated)[:, None], torch.bool),
            "terminated": self._tensor(terminated[:, None], torch.bool),
            "truncated": self._tensor(truncated[:, None], torch.bool),
        }, batch_size=self.batch_size, device=self.device)

    def joint_state(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Current ``[mocap xyz, r_close]`` and zero velocities ``[N, 4]`` (where a re-planned MP starts)."""
        pos = np.stack([self._start_of(e) for e in self.envs])
        return self._tensor(pos), torch.zeros(self.num_envs, NUM_DOF, device=self.device)

    def _succeeded(self) -> np.ndarray:
        hit = self._succ_last if self.success_at == "last" else self._succ_any
        return hit & ~self._unstable

    def success(self) -> torch.Tensor:
        """``[N]`` bool: the success of the steps taken so far (``success_at``), and no instability."""
        return self._tensor(self._succeeded(), torch.bool)

    @property
    def summary_keys(self) -> tuple[str, ...]:
        """The per-episode keys of :meth:`run_episodes` that :meth:`episode_summary` gives."""
        return ("success_any",)

    def episode_summary(self) -> dict[str, torch.Tensor]:
        """``{"success_any": [N]}`` of the episode stepped so far."""
        return {"success_any": self._tensor(self._succ_any & ~self._unstable)}

    # ------------------------------------------------------------------ rendering
    @property
    def render_spec(self) -> dict:
        """What the rollout loggers draw (erl.logging's ``render_spec``) beside the bodies: the paths of the
        fingers' centre (``obs[0:3]``, Meta-World's ``tcp_center``) and of the main object (``obs[4:7]``),
        and the goal (``obs[36:39]``); named apart from every body of the 50 tasks (``hand``, ``object``
        and ``obj`` are bodies)."""
        return {"paths": {"tcp": "hand_pos", "main_object": "object_pos"}, "points": {"goal": "goal_points"}}

    @staticmethod
    def _render_keys(obs: np.ndarray) -> dict[str, np.ndarray]:
        """:attr:`render_spec`'s keys of observations ``[N, S, 39]``: paths ``[N, S, 3]``, goal ``[N, 1, 3]``."""
        return {"hand_pos": obs[..., 0:3], "object_pos": obs[..., 4:7], "goal_points": obs[:, -1:, 36:39]}

    def render_state(self) -> dict[str, torch.Tensor]:
        """The current state's moving keys of :attr:`render_spec`, ``[N, 3]`` each, and the bodies' poses
        ``[N, B, 3 | 4]``, as :meth:`run_episodes` returns them per state (replanning)."""
        keys = self._render_keys(self._obs[:, None])
        ids = self._body_ids
        return {**{k: self._tensor(keys[k][:, 0]) for k in ("hand_pos", "object_pos")},
                "body_pos": self._tensor(np.stack([e.data.xpos[ids] for e in self.envs])),
                "body_quat": self._tensor(np.stack([e.data.xquat[ids] for e in self.envs]))}

    def render_geoms(self) -> list[dict]:
        """The geoms MuJoCo's viewer shows by default (:func:`tasks.geoms.visible_in_viewer`), each in
        its body's frame, meshes on :data:`MESH_CELL` cells; built once."""
        if self._geoms is None:
            self._geoms = render_geoms(self.envs[0].model, self._visible, mesh_cell=MESH_CELL)
        return [dict(g) for g in self._geoms]

    def render_static(self) -> dict[str, torch.Tensor]:
        """The episode's goal ``[N, 1, 3]`` (:attr:`render_spec`)."""
        return {"goal_points": self._tensor(self._render_keys(self._obs[:, None])["goal_points"])}

    # ------------------------------------------------------------------ episodic API
    def episode_spec(self) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
        """Shape (per episode) and dtype of every key :meth:`run_episodes` returns, without running one."""
        T, D, B, f, b = self.num_steps, NUM_DOF, len(self.body_names), torch.float32, torch.bool
        return {"observation": ((T + 1, OBS_DIM), f), "reward": ((T,), f), "done": ((T,), b),
                "pos": ((T + 1, D), f), "vel": ((T + 1, D), f), "pos_des": ((T, D), f), "vel_des": ((T, D), f), "action": ((T, D), f),
                "episode_return": ((), f), "success": ((), b), "unstable": ((), b),
                "context": ((self.context_dim,), f), "success_any": ((), f), "variant": ((), torch.int64),
                "hand_pos": ((T + 1, 3), f), "object_pos": ((T + 1, 3), f), "goal_points": ((1, 3), f),
                "body_pos": ((T + 1, B, 3), f), "body_quat": ((T + 1, B, 4), f)}

    def run_episodes(self, pos_des: torch.Tensor, vel_des: torch.Tensor) -> TensorDict:
        """Track desired trajectories from the current reset state for a whole episode.

        Args:
            pos_des: ``[N, T, 4]`` desired mocap position (m) and gripper command at ``control_times``.
            vel_des: ``[N, T, 4]`` desired velocities (the tracking law does not use them).

        Returns:
            TensorDict ``[N]``: ``observation`` ``[N, T+1, 39]`` (Meta-World's), ``reward`` ``[N, T]``,
            ``done``, ``pos`` ``[N, T+1, 4]`` (mocap xyz, r_close), ``vel`` (the mocap's steps over
            ``dt``, r_close's joint velocity), ``pos_des``, ``vel_des``,
            ``action`` ``[N, T, 4]`` (the env actions), ``episode_return``, ``success`` (``success_at``),
            ``success_any`` (any step, float for the summaries), ``unstable``, ``context``,
            ``variant`` (the goal variant's index), :attr:`render_spec`'s ``hand_pos``,
            ``object_pos`` ``[N, T+1, 3]`` and ``goal_points`` ``[N, 1, 3]``, and ``body_pos`` /
            ``body_quat`` ``[N, T+1, B, 3 | 4]`` (the poses of :attr:`body_names`, for the loggers).

        An episode with a non-finite desired value or state is ``unstable``: it holds its last
        state from that step on (reward 0, action 0), its ``pos_des`` / ``vel_des`` entries that are
        not finite are replaced by the start position / 0.
        """
        n, t = self.num_envs, self.num_steps
        for name, value in (("pos_des", pos_des), ("vel_des", vel_des)):
            if tuple(value.shape) != (n, t, NUM_DOF):
                raise ValueError(f"{name} must have shape [N, T, D] = {[n, t, NUM_DOF]}, got {list(value.shape)}")
        des = pos_des.detach().cpu().double().numpy()
        des_finite = np.isfinite(des).all(axis=-1)  # [N, T], once for the whole batch
        obs = np.zeros((n, t + 1, OBS_DIM))
        pos = np.zeros((n, t + 1, NUM_DOF))
        reward, action = np.zeros((n, t)), np.zeros((n, t, NUM_DOF))
        context = self._context_of(self._obs)
        grip_vel = np.zeros((n, t + 1))
        # every body's pose, copied whole per step (a copy of the drawn bodies' rows costs several
        # times more per step than of the whole array); the drawn ones are picked once, after the loop
        nbody = self.envs[0].model.nbody
        body_pos = np.zeros((n, t + 1, nbody, 3), dtype=np.float32)  # float32: what the output holds
        body_quat = np.zeros((n, t + 1, nbody, 4), dtype=np.float32)
        obs[:, 0], pos[:, 0] = self._obs, self._init_pos
        for i in range(n):
            data = self.envs[i].data
            mocap, r_close = data.mocap_pos, data.joint("r_close")  # views of the env's state, read every step
            xpos, xquat = data.xpos, data.xquat
            body_pos[i, 0], body_quat[i, 0] = xpos, xquat
            for k in range(t):
                if not self._unstable[i]:
                    reward[i, k], action[i, k] = self._step_env(i, des[i, k], bool(des_finite[i, k]))
                obs[i, k + 1] = self._obs[i]
                if self._unstable[i]:
                    pos[i, k + 1], action[i, k] = pos[i, k], 0.0
                    body_pos[i, k + 1], body_quat[i, k + 1] = body_pos[i, k], body_quat[i, k]
                else:  # _start_of, without its per-step name lookup and concatenation
                    pos[i, k + 1, :3], pos[i, k + 1, 3] = mocap[0], r_close.qpos[0]
                    grip_vel[i, k + 1] = r_close.qvel[0]
                    body_pos[i, k + 1], body_quat[i, k + 1] = xpos, xquat
            self._t[i] = t
        # the mocap moves by set positions (no velocity of its own): its steps over dt
        vel = np.concatenate([np.zeros((n, 1, 3)), np.diff(pos[..., :3], axis=1) / self.dt], 1)
        vel = np.concatenate([vel, grip_vel[..., None]], -1)
        done = np.zeros((n, t), dtype=bool)
        done[:, -1] = True
        f = self._tensor
        start = f(self._init_pos).unsqueeze(1).expand(n, t, NUM_DOF)
        pos_out = pos_des.to(self.device, torch.float32)
        vel_out = vel_des.to(self.device, torch.float32)
        pos_out = torch.where(torch.isfinite(pos_out), pos_out, start)
        vel_out = torch.where(torch.isfinite(vel_out), vel_out, torch.zeros_like(vel_out))
        unstable = self._unstable.copy()
        return TensorDict({
            "observation": f(obs), "reward": f(reward), "done": f(done, torch.bool), "pos": f(pos), "vel": f(vel),
            "pos_des": pos_out, "vel_des": vel_out, "action": f(action),
            "episode_return": f(reward.sum(-1)),
            "success": f(self._succeeded(), torch.bool),
            "success_any": f(self._succ_any & ~unstable), "unstable": f(unstable, torch.bool),
            "context": f(context), "variant": f(self._variant, torch.int64),
            **{k: f(v) for k, v in self._render_keys(obs).items()},
            "body_pos": f(body_pos[:, :, self._body_ids]), "body_quat": f(body_quat[:, :, self._body_ids]),
        }, batch_size=[n], device=self.device)

    def close(self, *args, **kwargs):
        for env in [*self.envs, *([self._probe] if self._probe is not None else [])]:
            env.close()
        super().close(*args, **kwargs)
