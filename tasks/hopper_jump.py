"""Batched hopper jump, the ERL benchmark task of fancy_gym's ``fancy/HopperJump-v0`` and its sparse
variant ``fancy/HopperJumpSparse-v0`` [1] (:class:`HopperJumpSparseEnv`, what TCE and TOP-ERL report).

A planar one-legged hopper (gymnasium's ``hopper.xml`` [2], loaded from the installed package)
starts standing 1.5 m high and must jump as high as possible and land near a goal on the floor, in
2 s. Its movement primitive lives in joint space (thigh, leg, foot: 3 DoF, rad) and is tracked by a
PD law whose action is the motors' control in [-1, 1] (gear 200, so the joint torque is 200 × action
N·m).

Taken from fancy_gym (github.com/ALRhub/fancy_gym, ``fancy_gym/envs/...``):

* ``mujoco/hopper_jump/hopper_jump.py``: frame skip 4 (``MujocoEnv.__init__(self, xml_file, 4, ...)``
  in ``HopperEnvCustomXML``) on the model's 2 ms RK4 step, so ``dt`` = 8 ms;
  ``MAX_EPISODE_STEPS_HOPPERJUMP = 250`` control steps (2 s); ``init_qpos[1] = 1.5``; ``reset_model``:
  joint noise ``qpos[3] ~ U(-0.5, 0)``, ``qpos[4] ~ U(-0.2, 0)``, ``qpos[5] ~ U(0, 0.785)`` rad, zero
  velocity, goal ``(x, 0, 0)`` with ``x ~ U(0.3, 1.35)`` m; ``step``: the reward (below),
  ``max_height`` = the largest torso height after any step (from 0), the floor contact (below); the
  ``foot_site`` (the point 0.06 m below the foot joint; gymnasium's model lacks it and gets it here,
  see :func:`load_model`).
* ``__init__.py``, ``register(id='fancy/HopperJump-v0', kwargs={"sparse": False, "healthy_reward": 1.0,
  "contact_weight": 0.0, "height_weight": 3.0})`` and ``register(id='fancy/HopperJumpSparse-v0',
  kwargs={"sparse": True})`` over ``HopperJumpEnv``'s defaults ``forward_reward_weight=1.0``,
  ``ctrl_cost_weight=1e-3``, ``healthy_reward=2.0``, ``contact_weight=2.0``, ``height_weight=10.0``,
  ``dist_weight=3.0``, ``terminate_when_unhealthy=False``, ``healthy_state_range=(-100, 100)``,
  ``healthy_z_range=(0.5, inf)``, ``healthy_angle_range=(-inf, inf)``.
* ``mujoco/hopper_jump/mp_wrapper.py``: the MP's joints ``qpos[3:6]`` / ``qvel[3:6]``
  (``current_pos`` / ``current_vel``) and the context (``context_mask``): the start joint positions
  (3) and the goal's x (1).
* ``registry.py``, ``_BB_DEFAULTS[...]['controller_kwargs']`` (the wrapper's ``mp_config`` is empty,
  so the defaults hold): ``'controller_type': 'motor', 'p_gains': 1.0, 'd_gains': 0.1``;
  ``black_box/black_box_wrapper.py`` ``step`` clips the PD output to the action space (the
  actuators' ``ctrlrange`` [-1, 1]) before every env step.
* TCE's and TOP-ERL's ``fancy_ProDMP_TCE/HopperJumpSparse-v0`` (github.com/BruceGeLi/fancy_gymnasium,
  branch ``tce_final``) is this env: ``envs/__init__.py`` registers the same ``HopperJumpSparse-v0``
  with ``add_mp_types=[..., 'ProDMP_TCE']``; ``registry.py`` ``_BB_DEFAULTS['ProDMP_TCE']`` holds only
  the same motor controller (p 1.0, d 0.1) and ``make_tce``, whose ``TCEWrapper`` clips the PD output
  the same way and runs the 250 steps; the MP itself is built by TCE_RL (``conf/mp/``). Its
  ``hopper_jump.py`` differs only in the ``info`` it returns (``has_left_floor``, ``num_steps``).

Floor contact (``step``, ``_is_floor_foot_contact``): a contact between the geoms ``floor`` and
``foot_geom`` (gymnasium's hopper.xml has both names: the plane and the foot's capsule) among the
MjData's contacts, looked for only until the hopper has landed. ``init_floor_contact``: the first
step with it (the hopper starts 0.25 m up and falls onto its foot); ``has_left_floor``: a later step
without it; ``contact_with_floor``: a step with it after that, the landing, where ``contact_dist`` =
:math:`\\lVert p^{foot} - g \\rVert` is taken (``None`` until then).

Reward of step ``t`` of ``T`` = 250 (``HopperJumpEnv.step``), from the state after the step:

.. math::
    R_t = w_h h_t - w_d \\lVert p^{foot}_t - g \\rVert - w_c\\,c_t + w_{ok}\\,\\mathrm{healthy}_t

    r_t = R_t - w_u \\lVert a_t \\rVert^2 \\ \\text{(dense)}, \\qquad
    r_t = [t = T]\\,R_t - w_u \\lVert a_t \\rVert^2 \\ \\text{(sparse)}

with :math:`h_t` the torso height :math:`z_t` (m; dense) or the largest so far, ``max_height``
(sparse), the foot site :math:`p^{foot}_t`, the goal :math:`g`, :math:`c_t` = ``contact_dist or 5``
(m: 5 until the landing), ``healthy`` = gymnasium's ``HopperEnv.is_healthy`` (:math:`z_t > 0.5` and
every entry of ``(qpos[2:], qvel)`` in (-100, 100)) and its ``healthy_reward`` property
``float(is_healthy or terminate_when_unhealthy) * healthy_reward`` (``terminate_when_unhealthy`` is
False in both registrations), and the clipped action :math:`a_t`. Dense weights
:math:`(w_h, w_d, w_c, w_{ok}, w_u)` = (3, 3, 0, 1, 1e-3), sparse (10, 3, 2, 2, 1e-3).

Observation (16, ``HopperJumpEnv._get_obs``): qpos (6), qvel clipped to [-10, 10] (6), foot site −
goal (3), goal x (1).

Success: the reference defines none (its metric is ``max_height``). erl's ``success`` is the
reference's own health test at the episode's last step: the hopper landed and stands (torso above
0.5 m), and the episode is not ``unstable``.

Differences, deliberate: the reward reads the torso height and foot site from the kinematics of the
state after each step, where the reference reads MuJoCo's ``xpos`` after ``mj_step``, those of the
last RK4 stage (typically 1e-7 m off, up to 1e-4 m at an impact); the floor contact likewise comes
from the collision of the state after the step (the reference's ``data.contact`` are the last RK4
stage's: a contact event moves by a step only where the foot crosses the contact margin between the
two). An episode that ends ``unstable`` never reaches step 250, so in the sparse task it gets only
its control costs. TCE_RL's ``make_mdp_reward`` (``mprl/util/util_experiment.py``: the rewards of the
``has_left_floor`` steps summed onto the first of them) belongs to its learner, not to the env:
:meth:`HopperJumpEnv.run_episodes` gives ``has_left_floor`` per step, declared as the task's reward
event (``capabilities.reward_event``, ``reward_event_key``), and ``algo.loss.mdp_reward=true`` applies
the transform in erl's TCE and TOP-ERL losses (:func:`erl.episode.mdp_reward`).

References:
    [1] fancy_gym, github.com/ALRhub/fancy_gym (``fancy_gym/envs/mujoco/hopper_jump/``), the task of
        F. Otto, O. Celik, H. Zhou, H. Ziesche, N. A. Vien, G. Neumann. "Deep Black-Box Reinforcement
        Learning with Movement Primitives", CoRL 2022, and of its successors (TCE, TOP-ERL).
    [2] gymnasium ``envs/mujoco/assets/hopper.xml`` (Hopper-v5's model), Farama Foundation.

Examples:
    >>> env = HopperJumpEnv(batch_size=[2], seed=0)
    >>> td = env.reset()
    >>> pos = td["init_pos"][:, None].expand(2, env.num_steps, 3)
    >>> out = env.run_episodes(pos, torch.zeros_like(pos))
    >>> out["max_height"].shape
    torch.Size([2])
"""

from __future__ import annotations

import importlib.resources
import os
from typing import Sequence

import mujoco
import numpy as np
import torch
from mujoco.batch import Batch, SimulationError
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import EnvBase

from tasks.geoms import render_geoms
from tasks.protocol import TaskCapabilities
from tasks.sharding import check_shard
from tasks.specs import start_spec

__all__ = ["HopperJumpEnv", "HopperJumpSparseEnv", "load_model"]

NUM_DOF = 3  # thigh, leg, foot joints: qpos[3:6]
FRAME_SKIP = 4  # hopper_jump.py: MujocoEnv.__init__(self, xml_file, 4, ...)
NUM_STEPS = 250  # hopper_jump.py: MAX_EPISODE_STEPS_HOPPERJUMP
INIT_HEIGHT = 1.5  # m, hopper_jump.py: self.init_qpos[1] = 1.5
# hopper_jump.py reset_model: noise_low[3] = -0.5, noise_low[4] = -0.2, noise_high[5] = 0.785 (rad)
JOINT_NOISE_LOW = np.array([-0.5, -0.2, 0.0])
JOINT_NOISE_HIGH = np.array([0.0, 0.0, 0.785])
GOAL_X_RANGE = (0.3, 1.35)  # m, hopper_jump.py reset_model: self.np_random.uniform(0.3, 1.35, 1)
KP, KD = 1.0, 0.1  # registry.py _BB_DEFAULTS controller_kwargs p_gains, d_gains
HEALTHY_Z_MIN = 0.5  # m, HopperJumpEnv healthy_z_range=(0.5, inf)
HEALTHY_STATE_MAX = 100.0  # HopperJumpEnv healthy_state_range=(-100.0, 100.0)
OBS_VEL_CLIP = 10.0  # gymnasium HopperEnv._get_obs: np.clip(qvel, -10, 10)
OBS_DIM = 16
#: the policy inputs a task may give as its context (``context=``; see :class:`HopperJumpEnv`)
CONTEXTS = ("mask", "observation")
NO_CONTACT_DIST = 5.0  # m, hopper_jump.py step: contact_reward = -(self.contact_dist or 5) * self._contact_weight
#: the geoms of hopper_jump.py ``_is_floor_foot_contact`` (gymnasium's hopper.xml names them alike)
FLOOR_GEOM, FOOT_GEOM = "floor", "foot_geom"
#: the foot site in gymnasium's ``foot`` body frame: fancy_gym's ``foot_site`` (0.065 m behind the
#: foot body's origin and 0.06 m down, i.e. 0.06 m below the foot joint) where gymnasium's foot body
#: origin sits 0.13 m forward and 0.1 m down from its joint (``foot`` pos / ``foot_joint`` pos)
FOOT_SITE_POS = (-0.13, 0.0, 0.04)
#: joint positions / velocities at or beyond this are a blown-up simulation (NaN fails the test too)
HUGE_VALUE = 1e8
_F32_MAX = float(np.finfo(np.float32).max)
_STAGE_VEL = int(mujoco.mjtStage.mjSTAGE_VEL)


def load_model() -> mujoco.MjModel:
    """gymnasium's hopper (``gymnasium/envs/mujoco/assets/hopper.xml`` of the installed package) with
    fancy_gym's ``foot_site`` added to the foot (:data:`FOOT_SITE_POS`)."""
    path = importlib.resources.files("gymnasium.envs.mujoco") / "assets" / "hopper.xml"
    if not path.is_file():
        raise FileNotFoundError(f"gymnasium's hopper model is not at {path}; install gymnasium (scripts/install.sh)")
    spec = mujoco.MjSpec.from_file(str(path))
    site = spec.body("foot").add_site()
    site.name, site.pos, site.size = "foot_site", list(FOOT_SITE_POS), [0.02, 0.0, 0.0]
    return spec.compile()


class HopperJumpEnv(EnvBase):
    """Batched hopper jump (``fancy/HopperJump-v0``); see the module docstring.

    Every env is one persistent ``MjData`` of a :class:`mujoco.batch.Batch`: a control step computes
    the PD law for all envs in numpy and runs the 4 substeps of all of them in C.

    Args:
        batch_size: ``[N]`` parallel episodes.
        seed: seed of the task's generator (start postures and goals).
        num_threads: physics threads (default: CPU count, at most N).
        healthy_reward, height_weight, dist_weight, contact_weight, ctrl_cost_weight: the reward's
            weights (``fancy/HopperJump-v0``'s by default).
        sparse: the reward of ``HopperJumpSparse-v0``: the task terms at the last step only, with
            ``max_height`` for the height (:class:`HopperJumpSparseEnv` has its weights).
        device: torch device of the outputs.
        shard: ``(offset, total)``: these ``N`` episodes are rows ``offset ..`` of a batch of
            ``total`` (see :mod:`tasks.sharding`); full resets then draw the whole batch.
        context: what the policy reads (:data:`CONTEXTS`): ``"mask"``, fancy_gym's ``context_mask``
            (the start joint positions and the goal x, 4 values); ``"observation"``, the whole
            16-value observation at the reset, as TCE_RL's policy reads it (its sampler passes the
            TCE wrapper's observation without a mask; the start time it appends is 0 at every
            reset, an input that moves no layer's output, so it is left out).
    """

    #: what erl may use beyond tasks.protocol.EpisodicTask; no joint limits (the hopper's actuators
    #: are torque-clipped, not speed-limited); the loggers draw its bodies' capsules
    capabilities = TaskCapabilities(shardable=True, replannable=True, renderable=True, bodies=True,
                                    step_summaries=True, reward_event=True)
    #: the reward event (tasks.protocol.HasRewardEvent): once the foot has left the floor the reward
    #: is that of the jump so far (TCE_RL's make_mdp_reward reads the same flag for HopperJump tasks)
    reward_event_key = "has_left_floor"
    #: ``step``'s action is the desired ``[pos, vel]`` of the next control step, tracked by the PD law
    action_mode = "pd"

    def __init__(
        self,
        batch_size: Sequence[int] = (1,),
        seed: int | None = 0,
        num_threads: int | None = None,
        healthy_reward: float = 1.0,
        height_weight: float = 3.0,
        dist_weight: float = 3.0,
        contact_weight: float = 0.0,
        ctrl_cost_weight: float = 1e-3,
        sparse: bool = False,
        device: str | torch.device = "cpu",
        shard: tuple[int, int] | None = None,
        context: str = "mask",
    ):
        batch_size = torch.Size([batch_size] if isinstance(batch_size, int) else batch_size)
        if len(batch_size) != 1 or batch_size[0] < 1:
            raise ValueError(f"batch_size must be [N] with N >= 1, got {list(batch_size)}")
        if num_threads is not None and (not isinstance(num_threads, int) or num_threads < 1):
            raise ValueError(f"num_threads must be a positive int or None, got {num_threads!r}")
        weights = dict(healthy_reward=healthy_reward, height_weight=height_weight, dist_weight=dist_weight,
                       contact_weight=contact_weight, ctrl_cost_weight=ctrl_cost_weight)
        for name, value in weights.items():
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
        if not isinstance(sparse, bool):
            raise ValueError(f"sparse must be True or False, got {sparse!r}")
        if context not in CONTEXTS:
            raise ValueError(f"context must be one of {list(CONTEXTS)}, got {context!r}")
        super().__init__(device=device, batch_size=batch_size)
        n = self.num_envs = batch_size[0]
        self.episode_offset, self.episodes_total = check_shard(shard, n)
        self.healthy_reward, self.height_weight = float(healthy_reward), float(height_weight)
        self.dist_weight, self.ctrl_cost_weight = float(dist_weight), float(ctrl_cost_weight)
        self.contact_weight, self.sparse = float(contact_weight), sparse
        self.model = load_model()
        self.num_dof, self.num_steps = NUM_DOF, NUM_STEPS
        self.dt = float(self.model.opt.timestep) * FRAME_SKIP
        self.duration = self.dt * NUM_STEPS
        self.control_times = self.dt * torch.arange(1, NUM_STEPS + 1, dtype=torch.float32, device=self.device)
        self.context = context
        self.context_dim, self.obs_dim = (NUM_DOF + 1 if context == "mask" else OBS_DIM), OBS_DIM
        self.num_threads = min(os.cpu_count() or 1, n) if num_threads is None else min(num_threads, n)
        self._batch = Batch(self.model, n, nthread=self.num_threads, persistent=True)
        self._v = {k: self._batch.bind(k) for k in ("qpos", "qvel", "ctrl", "xpos", "xquat", "site_xpos", "ncon")}
        #: the bodies whose poses run_episodes returns (body_pos / body_quat dim 2; "world" is the identity)
        self.body_names = [self.model.body(b).name for b in range(self.model.nbody)]
        self._torso = self.model.body("torso").id
        self._foot_site = self.model.site("foot_site").id
        self._floor_foot = np.array([self.model.geom(FLOOR_GEOM).id, self.model.geom(FOOT_GEOM).id])
        # mujoco.batch binds no contact list: an env's contacts are read from a copy of its MjData
        self._scratch = mujoco.MjData(self.model)
        self._ctrl_low, self._ctrl_high = self.model.actuator_ctrlrange[:, 0], self.model.actuator_ctrlrange[:, 1]
        self._rng = np.random.default_rng(0 if seed is None else int(seed))
        self._goal_x = np.zeros(n)
        self._init_joints = np.zeros((n, NUM_DOF))
        self._t = np.zeros(n, dtype=np.int64)
        self._max_height = np.zeros(n)
        self._unstable = np.zeros(n, dtype=bool)
        # hopper_jump.py's init_floor_contact, has_left_floor, contact_with_floor, contact_dist (NaN: None)
        self._touched, self._left, self._landed = (np.zeros(n, dtype=bool) for _ in range(3))
        self._contact_dist = np.full(n, np.nan)
        self._goal_dist = np.zeros(n)
        self._start_obs = np.zeros((n, OBS_DIM))  # the observation at the reset ("observation" contexts)
        #: contexts of the whole batch at the last full reset (tasks.sharding)
        self.batch_contexts = torch.zeros(self.episodes_total, self.context_dim, device=self.device)
        self._make_specs()
        # a state to start from before the first reset, drawn from nothing: a shard's generator must
        # stay in step with the whole batch's (tasks.sharding)
        self._reset_rows(np.arange(n), np.zeros((n, NUM_DOF)), np.full(n, GOAL_X_RANGE[0]))

    def _make_specs(self) -> None:
        n, dev = self.num_envs, self.device
        self.observation_spec = start_spec(n, OBS_DIM, self.context_dim, NUM_DOF, dev)
        # step-wise action: desired joint positions (rad) and velocities (rad/s) of the step
        self.action_spec = Unbounded(shape=(n, 2 * NUM_DOF), device=dev)
        self.reward_spec = Unbounded(shape=(n, 1), device=dev)

    # ------------------------------------------------------------------ reset
    def _set_seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(0 if seed is None else int(seed))

    def _draw(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """``k`` start joint positions ``[k, 3]`` (rad) and goal x ``[k]`` (m), as ``reset_model``."""
        joints = self._rng.uniform(JOINT_NOISE_LOW, JOINT_NOISE_HIGH, size=(k, NUM_DOF))
        goal_x = self._rng.uniform(*GOAL_X_RANGE, size=k)
        return joints, goal_x

    def _reset_rows(self, rows: np.ndarray, joints: np.ndarray, goal_x: np.ndarray) -> None:
        b, v = self._batch, self._v
        b.reset(rows, stage=0)
        qpos = np.tile(self.model.qpos0, (rows.size, 1))
        qpos[:, 1] = INIT_HEIGHT
        qpos[:, 3:6] += joints
        v["qpos"][rows], v["qvel"][rows] = qpos, 0.0
        b.forward(rows, stage=_STAGE_VEL)
        self._init_joints[rows], self._goal_x[rows] = joints, goal_x
        self._t[rows], self._max_height[rows], self._unstable[rows] = 0, 0.0, False
        self._touched[rows], self._left[rows], self._landed[rows] = False, False, False
        self._contact_dist[rows] = np.nan
        self._goal_dist[rows] = np.linalg.norm(self._v["site_xpos"][rows, self._foot_site] - self._goal(rows), axis=1)
        self._start_obs[rows] = self._observation(rows)

    def _goal(self, rows=slice(None)) -> np.ndarray:
        """The goals ``[N, 3]`` (m) of ``rows``: on the floor at their goal x."""
        x = self._goal_x[rows]
        return np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=1)

    def _context(self) -> np.ndarray:
        if self.context == "observation":
            return self._start_obs.copy()
        return self._contexts_of(self._init_joints, self._goal_x)

    def _contexts_of(self, joints: np.ndarray, goal_x: np.ndarray) -> np.ndarray:
        """The contexts ``[k, C]`` of starts ``joints`` ``[k, 3]``, ``goal_x`` ``[k]``, without resetting
        an env: the whole batch's, of which a shard simulates only its own rows (tasks.sharding)."""
        if self.context == "mask":
            return np.concatenate([joints, goal_x[:, None]], axis=1)
        # the reset observation: qpos, zero qvel, foot site - goal, goal x; the foot site from the
        # kinematics of the start posture, as _reset_rows's forward pass computes it
        obs = np.zeros((len(goal_x), OBS_DIM))
        d = self._scratch
        for i in range(len(goal_x)):
            d.qpos[:] = self.model.qpos0
            d.qpos[1] = INIT_HEIGHT
            d.qpos[3:6] += joints[i]
            d.qvel[:] = 0.0
            mujoco.mj_kinematics(self.model, d)
            obs[i, :6] = d.qpos
            obs[i, 12:15] = d.site_xpos[self._foot_site] - (goal_x[i], 0.0, 0.0)
        obs[:, 15] = goal_x
        return obs

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        n = self.num_envs
        mask = np.ones(n, dtype=bool)
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(n).cpu().numpy().astype(bool)
        k = int(mask.sum())
        if self.episodes_total != n and k not in (0, n):
            raise ValueError(f"a shard (episodes {self.episode_offset}.. of {self.episodes_total}) resets all its "
                             f"{n} episodes at once, got a mask of {k}")
        if k == n:  # a full reset: draw the whole batch, keep this shard's rows
            joints, goal_x = self._draw(self.episodes_total)
            self.batch_contexts = self._tensor(self._contexts_of(joints, goal_x))
            rows = slice(self.episode_offset, self.episode_offset + n)
            self._reset_rows(np.arange(n), joints[rows], goal_x[rows])
        elif k:
            self._reset_rows(np.flatnonzero(mask), *self._draw(k))
        return TensorDict({**self._start_keys(), "observation": self._tensor(self._observation()),
                           "done": torch.zeros(n, 1, dtype=torch.bool, device=self.device),
                           "terminated": torch.zeros(n, 1, dtype=torch.bool, device=self.device)},
                          batch_size=self.batch_size, device=self.device)

    def _start_keys(self) -> dict[str, torch.Tensor]:
        return {"context": self._tensor(self._context()), "init_pos": self._tensor(self._init_joints),
                "init_vel": torch.zeros(self.num_envs, NUM_DOF, device=self.device)}

    def _tensor(self, x: np.ndarray, dtype=torch.float32) -> torch.Tensor:
        return torch.as_tensor(np.ascontiguousarray(x), dtype=dtype, device=self.device)

    # ------------------------------------------------------------------ one control step
    def _observation(self, rows=slice(None)) -> np.ndarray:
        v = self._v
        goal_x = self._goal_x[rows]
        goal = np.zeros((len(goal_x), 3))
        goal[:, 0] = goal_x
        return np.concatenate([v["qpos"][rows], np.clip(v["qvel"][rows], -OBS_VEL_CLIP, OBS_VEL_CLIP),
                               v["site_xpos"][rows, self._foot_site] - goal, goal_x[:, None]], axis=1)

    def _health(self) -> np.ndarray:
        """``[N]`` bool: gymnasium's ``HopperEnv.is_healthy`` of the state now."""
        v = self._v
        state = np.concatenate([v["qpos"][:, 2:], v["qvel"]], axis=1)  # state_vector()[2:]
        return (np.abs(state) < HEALTHY_STATE_MAX).all(axis=1) & (v["qpos"][:, 1] > HEALTHY_Z_MIN)

    def _floor_contact(self, rows: np.ndarray) -> np.ndarray:
        """``[N]`` bool: ``_is_floor_foot_contact`` of the state now, for the envs ``rows`` (False elsewhere)."""
        found = np.zeros(self.num_envs, dtype=bool)
        for i in np.flatnonzero(rows & (self._v["ncon"] > 0)):
            self._batch.get_data(int(i), self._scratch)
            geoms = self._scratch.contact.geom  # [ncon, 2]
            found[i] = ((geoms == self._floor_foot) | (geoms == self._floor_foot[::-1])).all(axis=1).any()
        return found

    def _advance(self, action: np.ndarray, alive: np.ndarray, last: np.ndarray | bool) -> dict[str, np.ndarray]:
        """The reward ``[N]`` of the state now, after a step that applied ``action`` ``[N, 3]``, as
        hopper_jump.py's ``step`` computes it; advances the ``alive`` envs' episode records (largest
        height, floor contact, landing distance). ``last``: whether that step was the episode's last."""
        v = self._v
        height = v["xpos"][:, self._torso, 2]  # get_body_com("torso")[2]
        foot = v["site_xpos"][:, self._foot_site].copy()
        goal_dist = np.sqrt((foot[:, 0] - self._goal_x) ** 2 + foot[:, 1] ** 2 + foot[:, 2] ** 2)
        healthy = self._health()
        self._max_height = np.where(alive, np.maximum(self._max_height, height), self._max_height)
        self._goal_dist = np.where(alive, goal_dist, self._goal_dist)
        # the reference's contact flags, in its order; it stops looking once the hopper has landed
        contact = self._floor_contact(alive & ~self._landed)
        self._touched |= contact
        self._left |= alive & self._touched & ~contact
        landing = ~self._landed & self._left & contact
        self._landed |= landing
        self._contact_dist = np.where(landing, goal_dist, self._contact_dist)
        task = (self.height_weight * (self._max_height if self.sparse else height) - self.dist_weight * goal_dist
                - self.contact_weight * self._contact_term() + self.healthy_reward * healthy)
        if self.sparse:  # hopper_jump.py: only once self._steps >= MAX_EPISODE_STEPS_HOPPERJUMP
            task = np.where(last, task, 0.0)
        reward = task - self.ctrl_cost_weight * (action**2).sum(axis=1)
        return {"reward": reward, "height": height, "healthy": healthy, "foot": foot}

    def _control_step(self, ids: np.ndarray, q_des: np.ndarray, qd_des: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One control step of envs ``ids`` (the others hold): the clipped PD action ``[N, 3]``, held for
        :data:`FRAME_SKIP` substeps; returns the action and which of ``ids`` failed in MuJoCo."""
        v = self._v
        q, qd = v["qpos"][:, 3:6], v["qvel"][:, 3:6]
        action = np.clip(KP * (q_des - q) + KD * (qd_des - qd), self._ctrl_low, self._ctrl_high)  # motor + clip
        action[np.setdiff1d(np.arange(self.num_envs), ids)] = 0.0
        v["ctrl"][:] = action
        raised = np.zeros(self.num_envs, dtype=bool)
        if ids.size:
            try:
                self._batch.step(ids, nstep=FRAME_SKIP, stage=_STAGE_VEL)
            except SimulationError as err:  # those envs kept their state before the call
                raised[np.asarray(err.ids, dtype=np.int64)] = True
        return action, raised

    # ------------------------------------------------------------------ step-wise TorchRL API
    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        n = self.num_envs
        act = tensordict.get("action").detach().cpu().double().numpy().reshape(n, 2 * NUM_DOF)
        active = (self._t < NUM_STEPS) & ~self._unstable
        bad = active & ~(np.abs(act) <= _F32_MAX).all(axis=1)  # an untrackable request fails the env
        self._unstable |= bad
        active &= ~bad
        before = (self._v["qpos"].copy(), self._v["qvel"].copy())
        action, raised = self._control_step(np.flatnonzero(active), np.where(bad[:, None], 0.0, act[:, :3]),
                                            np.where(bad[:, None], 0.0, act[:, 3:]))
        blown = active & (raised | ~self._finite_state())
        if blown.any():  # back to the state before the step, held (unstable)
            self._restore(np.flatnonzero(blown), before[0], before[1])
            self._unstable |= blown
            active &= ~blown
        terms = self._advance(action, active, self._t + 1 >= NUM_STEPS)
        reward = np.where(active, terms["reward"], 0.0)
        self._t = np.where(active, self._t + 1, self._t)
        done = (self._t >= NUM_STEPS) | self._unstable
        return TensorDict({**self._start_keys(), "observation": self._tensor(self._observation()),
                           "reward": self._tensor(reward[:, None]),
                           "done": torch.as_tensor(done[:, None], device=self.device),
                           "terminated": torch.as_tensor(done[:, None], device=self.device)},
                          batch_size=self.batch_size, device=self.device)

    def _finite_state(self) -> np.ndarray:
        v = self._v
        return (np.abs(v["qpos"]) < HUGE_VALUE).all(axis=1) & (np.abs(v["qvel"]) < HUGE_VALUE).all(axis=1)

    def _restore(self, rows: np.ndarray, qpos: np.ndarray, qvel: np.ndarray) -> None:
        self._v["qpos"][rows], self._v["qvel"][rows] = qpos[rows], qvel[rows]
        self._batch.forward(rows, stage=_STAGE_VEL)

    def joint_state(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The joints' current positions and velocities ``[N, 3]`` each (float64): where a re-planned
        MP starts (erl.collect.replanning_env)."""
        return (self._tensor(self._v["qpos"][:, 3:6], torch.float64),
                self._tensor(self._v["qvel"][:, 3:6], torch.float64))

    def success(self) -> torch.Tensor:
        """``[N]`` bool: erl's success (healthy now, not unstable) for episodes stepped through ``step``."""
        return torch.as_tensor(self._healthy_now() & ~self._unstable, device=self.device)

    def _healthy_now(self) -> np.ndarray:
        return self._health()

    @property
    def summary_keys(self) -> tuple[str, ...]:
        """The per-episode keys of :meth:`run_episodes` that :meth:`episode_summary` gives."""
        return ("max_height", "goal_dist", "contact_dist")

    def episode_summary(self) -> dict[str, torch.Tensor]:
        """``max_height``, ``goal_dist`` and ``contact_dist`` ``[N]`` (m) of the episode stepped so far
        (see :meth:`run_episodes`)."""
        return {"max_height": self._tensor(self._max_height), "goal_dist": self._tensor(self._goal_dist),
                "contact_dist": self._tensor(self._contact_term())}

    def _contact_term(self) -> np.ndarray:
        """``[N]`` (m): the reward's ``contact_dist or 5``: the landing's foot-to-goal distance,
        :data:`NO_CONTACT_DIST` where there was none (or, as ``or`` reads it, where it is exactly 0)."""
        return np.where(self._landed & (self._contact_dist != 0.0), self._contact_dist, NO_CONTACT_DIST)

    # ------------------------------------------------------------------ episodic hot path
    @property
    def render_spec(self) -> dict:
        """What the rollout loggers draw (erl.logging's ``render_spec``) beside the bodies: the paths of the
        torso's origin and of the foot site (whose height and distance the reward reads), the goal."""
        return {"paths": {"torso_origin": "torso_pos", "foot_site": "foot_pos"}, "points": {"goal": "goal_pos"}}

    def render_state(self) -> dict[str, torch.Tensor]:
        """The torso and foot positions now ``[N, 3]`` (m) and the bodies' poses, as :meth:`run_episodes`
        returns them per state: for episodes stepped through ``step``."""
        v = self._v
        return {"torso_pos": self._tensor(v["xpos"][:, self._torso]),
                "foot_pos": self._tensor(v["site_xpos"][:, self._foot_site]),
                "body_pos": self._tensor(v["xpos"]), "body_quat": self._tensor(v["xquat"])}

    def render_geoms(self) -> list[dict]:
        """The hopper's capsules (:func:`tasks.geoms.render_geoms`), each in its body's frame; the floor
        plane is not drawn."""
        return render_geoms(self.model)

    def render_static(self) -> dict[str, torch.Tensor]:
        """The goal ``[N, 1, 3]`` (m): on the floor at the episode's goal x."""
        goal = np.zeros((self.num_envs, 1, 3))
        goal[:, 0, 0] = self._goal_x
        return {"goal_pos": self._tensor(goal)}

    def episode_spec(self) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
        """Shape (per episode) and dtype of every key :meth:`run_episodes` returns, without running one."""
        T, D, f, b = NUM_STEPS, NUM_DOF, torch.float32, torch.bool
        nq, nv, B = self.model.nq, self.model.nv, self.model.nbody
        return {"observation": ((T + 1, OBS_DIM), f), "reward": ((T,), f), "done": ((T,), b),
                "pos": ((T + 1, D), f), "vel": ((T + 1, D), f), "pos_des": ((T, D), f), "vel_des": ((T, D), f),
                "action": ((T, D), f), "episode_return": ((), f), "success": ((), b), "unstable": ((), b),
                "context": ((self.context_dim,), f), "max_height": ((), f), "qpos": ((T + 1, nq), f),
                "qvel": ((T + 1, nv), f), "torso_pos": ((T + 1, 3), f), "foot_pos": ((T + 1, 3), f),
                "goal_pos": ((1, 3), f), "healthy": ((T,), b), "goal_dist": ((), f), "contact_dist": ((), f),
                "has_left_floor": ((T,), b), "body_pos": ((T + 1, B, 3), f), "body_quat": ((T + 1, B, 4), f)}

    def run_episodes(self, pos_des, vel_des) -> TensorDictBase:
        """Track desired joint trajectories for whole episodes from the reset state, all envs at once.

        Args:
            pos_des (torch.Tensor | np.ndarray): desired joint positions ``[N, T, 3]`` (rad) at
                :attr:`control_times`.
            vel_des (torch.Tensor | np.ndarray): desired joint velocities ``[N, T, 3]`` (rad/s).

        Returns:
            TensorDict ``[N]`` with the keys of docs/interfaces.md (``observation`` ``[N, T+1, 16]``,
            ``reward`` ``[N, T]``, ``done``, ``pos`` / ``vel`` ``[N, T+1, 3]`` (joints), ``pos_des``,
            ``vel_des``, ``action`` ``[N, T, 3]`` (the clipped motor control; torque = 200 × action
            N·m), ``episode_return``, ``success``, ``unstable``, ``context``) plus ``max_height``
            ``[N]`` (m), ``qpos`` / ``qvel`` ``[N, T+1, 6]`` (the whole state), ``torso_pos`` /
            ``foot_pos`` ``[N, T+1, 3]`` (m), ``goal_pos`` ``[N, 1, 3]``, ``healthy`` ``[N, T]``,
            ``goal_dist`` ``[N]`` (m, the foot site's distance to the goal after the last step),
            ``contact_dist`` ``[N]`` (m, at the landing; 5, the reward's value, where the hopper
            never landed after leaving the floor) and ``has_left_floor`` ``[N, T]`` (the
            reference's flag after each step: what TCE_RL's ``make_mdp_reward`` reads), ``body_pos``
            / ``body_quat`` ``[N, T+1, B, 3 | 4]`` (the poses of :attr:`body_names`, for the loggers).

        An episode whose request float32 cannot hold (NaN, inf, beyond 3.4e38) at some step, or whose
        simulation fails there, is ``unstable``: it holds its state from that step on, with zero
        reward and action; its ``pos_des`` / ``vel_des`` there are the held joint positions / 0. The
        other episodes run as without it; only shapes are refused.
        """
        n, T, D = self.num_envs, NUM_STEPS, NUM_DOF
        pos_des, vel_des = self._as_array(pos_des, "pos_des"), self._as_array(vel_des, "vel_des")
        if (self._t != 0).any() or self._unstable.any():
            raise RuntimeError("run_episodes() needs freshly reset envs: call reset() first "
                               f"(envs {np.flatnonzero(self._t != 0).tolist()} have already stepped)")
        lost = ~(np.abs(pos_des) <= _F32_MAX) | ~(np.abs(vel_des) <= _F32_MAX)  # [N, T, D]
        step_lost = lost.any(axis=2)
        first_lost = np.where(step_lost.any(axis=1), step_lost.argmax(axis=1), T)  # T: none
        q_des, qd_des = np.where(lost, 0.0, pos_des), np.where(lost, 0.0, vel_des)
        v = self._v
        qpos, qvel = np.zeros((n, T + 1, self.model.nq)), np.zeros((n, T + 1, self.model.nv))
        torso, foot = np.zeros((n, T + 1, 3)), np.zeros((n, T + 1, 3))
        body_pos, body_quat = np.zeros((n, T + 1, self.model.nbody, 3)), np.zeros((n, T + 1, self.model.nbody, 4))
        reward, action = np.zeros((n, T)), np.zeros((n, T, D))
        healthy, left = np.zeros((n, T), dtype=bool), np.zeros((n, T), dtype=bool)
        qpos[:, 0], qvel[:, 0] = v["qpos"], v["qvel"]
        torso[:, 0], foot[:, 0] = v["xpos"][:, self._torso], v["site_xpos"][:, self._foot_site]
        body_pos[:, 0], body_quat[:, 0] = v["xpos"], v["xquat"]
        alive = np.ones(n, dtype=bool)
        for t in range(T):
            alive &= first_lost != t
            a, raised = self._control_step(np.flatnonzero(alive), q_des[:, t], qd_des[:, t])
            blown = alive & (raised | ~self._finite_state())
            if blown.any():
                self._restore(np.flatnonzero(blown), qpos[:, t], qvel[:, t])
                alive &= ~blown
            terms = self._advance(a, alive, t == T - 1)
            qpos[:, t + 1], qvel[:, t + 1] = v["qpos"], v["qvel"]
            torso[:, t + 1], foot[:, t + 1] = v["xpos"][:, self._torso], terms["foot"]
            body_pos[:, t + 1], body_quat[:, t + 1] = v["xpos"], v["xquat"]
            reward[:, t] = np.where(alive, terms["reward"], 0.0)
            action[:, t] = np.where(alive[:, None], a, 0.0)
            healthy[:, t] = terms["healthy"] & alive
            left[:, t] = self._left
        self._unstable = ~alive
        self._t[:] = T
        held = np.broadcast_to(qpos[:, :T, 3:6], lost.shape)
        pos_des = np.where(lost, held, pos_des)
        vel_des = np.where(lost, 0.0, vel_des)
        obs = np.concatenate([qpos, np.clip(qvel, -OBS_VEL_CLIP, OBS_VEL_CLIP),
                              foot - np.stack([self._goal_x, np.zeros(n), np.zeros(n)], axis=1)[:, None],
                              np.broadcast_to(self._goal_x[:, None, None], (n, T + 1, 1))], axis=2)
        success = healthy[:, -1] & alive
        goal = np.zeros((n, 1, 3))
        goal[:, 0, 0] = self._goal_x
        done = np.zeros((n, T), dtype=bool)
        done[:, -1] = True
        f = self._tensor
        reward32 = f(reward)
        return TensorDict({
            "observation": f(obs), "reward": reward32, "done": torch.as_tensor(done, device=self.device),
            "pos": f(qpos[..., 3:6]), "vel": f(qvel[..., 3:6]), "pos_des": f(pos_des), "vel_des": f(vel_des),
            "action": f(action), "episode_return": reward32.sum(-1),
            "success": torch.as_tensor(success, device=self.device),
            "unstable": torch.as_tensor(~alive, device=self.device), "context": f(self._context()),
            "max_height": f(self._max_height), "qpos": f(qpos), "qvel": f(qvel), "torso_pos": f(torso),
            "foot_pos": f(foot), "goal_pos": f(goal), "healthy": torch.as_tensor(healthy, device=self.device),
            "goal_dist": f(self._goal_dist), "contact_dist": f(self._contact_term()),
            "has_left_floor": torch.as_tensor(left, device=self.device), "body_pos": f(body_pos),
            "body_quat": f(body_quat),
        }, batch_size=[n], device=self.device)

    def _as_array(self, x, name: str) -> np.ndarray:
        shape = (self.num_envs, NUM_STEPS, NUM_DOF)
        if isinstance(x, torch.Tensor):
            x = x.detach().cpu().double().numpy()
        x = np.asarray(x, dtype=np.float64)
        if x.shape != shape:
            raise ValueError(f"{name} must have shape [N, T, D] = {list(shape)}, got {list(x.shape)}")
        return x


class HopperJumpSparseEnv(HopperJumpEnv):
    """``fancy/HopperJumpSparse-v0`` (TCE's and TOP-ERL's hopper task): :class:`HopperJumpEnv` with
    ``sparse=True`` and ``HopperJumpEnv``'s constructor defaults of fancy_gym's ``hopper_jump.py`` as
    the weights; see the module docstring.

    Examples:
        >>> env = HopperJumpSparseEnv(batch_size=[2], seed=0)
        >>> td = env.reset()
        >>> pos = td["init_pos"][:, None].expand(2, env.num_steps, 3)
        >>> out = env.run_episodes(pos, torch.zeros_like(pos))
        >>> bool((out["reward"][:, :-1] <= 0).all())  # only control costs before the last step
        True
    """

    def __init__(
        self,
        batch_size: Sequence[int] = (1,),
        seed: int | None = 0,
        num_threads: int | None = None,
        healthy_reward: float = 2.0,
        height_weight: float = 10.0,
        dist_weight: float = 3.0,
        contact_weight: float = 2.0,
        ctrl_cost_weight: float = 1e-3,
        device: str | torch.device = "cpu",
        shard: tuple[int, int] | None = None,
        context: str = "mask",
    ):
        super().__init__(batch_size=batch_size, seed=seed, num_threads=num_threads, healthy_reward=healthy_reward,
                         height_weight=height_weight, dist_weight=dist_weight, contact_weight=contact_weight,
                         ctrl_cost_weight=ctrl_cost_weight, sparse=True, device=device, shard=shard,
                         context=context)
