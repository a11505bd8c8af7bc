"""Batched box pushing with a 7-DoF Panda and a rod, as a TorchRL env with an episodic hot path."""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from typing import Sequence

import mujoco
import numpy as np
from mujoco.batch import Batch, SimulationError
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from tasks.box_pushing import rewards as R
from tasks.box_pushing.change import CHANGES, PhysicsChange
from tasks.box_pushing.ik import solve_ik
from tasks.protocol import TaskCapabilities
from tasks.sharding import check_shard
from tasks.box_pushing.model import (
    BOX_REGION, BOX_REST_Z, CONTROL_DT, FIXED_START, KD, KP, MIN_GOAL_DISTANCE, NUM_DOF, NUM_STEPS,
    NUM_SUBSTEPS, PD_TORQUE_LIMIT, Q_MAX, Q_MIN, QD_MAX, QDD_MAX, TAU_MAX, TIP_HEIGHT, SceneIndex, load_model,
    render_geoms,
)

__all__ = ["BoxPushingEnv"]

ACTION_MODES = ("pd", "torque")
OBS_DIM = 31  # qpos 7, qvel 7, box pos 3, box quat 4, goal pos 3, goal quat 4, rod tip 3
_BAD_WARNINGS = [int(w) for w in (
    mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL, mujoco.mjtWarning.mjWARN_BADQACC,
    mujoco.mjtWarning.mjWARN_BADCTRL, mujoco.mjtWarning.mjWARN_CONTACTFULL, mujoco.mjtWarning.mjWARN_CNSTRFULL,
)]
_STATE_SPEC = mujoco.mjtState.mjSTATE_PHYSICS
_INTEGRATION_STATE = mujoco.mjtState.mjSTATE_INTEGRATION
_STAGE_NONE, _STAGE_VEL = int(mujoco.mjtStage.mjSTAGE_NONE), int(mujoco.mjtStage.mjSTAGE_VEL)
#: joint positions / velocities (rad, rad/s) at or beyond this, measured or desired, are a blown-up
#: episode: a state has failed, a desired value cannot be tracked (NaN fails the comparisons too)
HUGE_VALUE = 1e8
_F32_MAX = float(np.finfo(np.float32).max)


def _yaw_quat(yaw: np.ndarray) -> np.ndarray:
    """Quaternions (w, x, y, z) of rotations by ``yaw`` [...] (rad) about the world z axis."""
    return np.stack([np.cos(yaw / 2), np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2)], axis=-1)


def _quat_rotate(quat: np.ndarray, vec: np.ndarray) -> np.ndarray:
    """Rotate ``vec`` [3] by unit quaternions ``quat`` [..., 4] (w, x, y, z)."""
    w, u = quat[..., :1], quat[..., 1:]
    t = 2.0 * np.cross(u, np.broadcast_to(vec, u.shape))
    return vec + w * t + np.cross(u, t)


def _pd_torque(q_des, qd_des, q, qd, bias) -> tuple[np.ndarray, np.ndarray]:
    """fancy_gym's PD law, held for a control step's substeps: ``a = clip(K_p (q_des − q) + K_d (q̇_des − q̇),
    ±10 N m)`` and the applied ``τ = clip(a + bias, ±τ_max)`` with the gravity/Coriolis ``bias``."""
    a = np.clip(KP * (q_des - q) + KD * (qd_des - qd), -PD_TORQUE_LIMIT, PD_TORQUE_LIMIT)
    return a, np.clip(a + bias, -TAU_MAX, TAU_MAX)


class BoxPushingEnv(EnvBase):
    """Push a box on a table to a goal position and yaw with a rod held by a Franka Panda.

    The benchmark task of [1, 2, 3] after fancy_gym's implementation [4], on our own MJCF
    (``tasks/assets/box_pushing_scene.xml`` with ``panda_rod.xml``): 2 ms physics steps, 10 per
    control step (``dt`` = 0.02 s), 100 control steps (2 s) per episode.

    Control ("pd" mode and :meth:`run_episodes`): at every control step

    .. math::

        a = \\mathrm{clip}(K_p (q_{des} - q) + K_d (\\dot q_{des} - \\dot q), -10, 10), \\qquad
        \\tau = \\mathrm{clip}(a + b(q, \\dot q), -\\tau_{max}, \\tau_{max})

    with the bias (gravity + Coriolis) forces :math:`b` (MuJoCo's ``qfrc_bias``) at the step's start.
    As in [4], whose reference results use it, :math:`\\tau` is computed **once per control step and
    held** for its 10 physics substeps (a zero-order hold; the substeps run in C).  In "torque" mode the
    action is the joint torque itself (N m), clipped to the torque limits unless ``clip_torque=False``.

    Reset: the box starts at (0.4, 0.3) with yaw 0, or (``random_start=True``) uniformly in x in
    [0.3, 0.6] m, y in [-0.45, 0.45] m, yaw in [0, 2 pi).  The goal is uniform in the same region,
    resampled until it is at least 0.3 m from the start box.  The arm is put by inverse kinematics
    (:func:`tasks.box_pushing.ik.solve_ik`) with the rod pointing straight down and its tip 3 cm above
    the box's base plate (the start posture, a function of the box's start position alone), then the
    scene settles for ``settle_steps`` control steps under the PD controller holding that posture: the
    box comes to rest on the table, and the arm stays exactly at the posture (at rest with
    :math:`q_{des} = q` the law's torque is the bias force itself).

    Context (``td["context"]``): goal (x, y, sin yaw, cos yaw) (4 values); with ``random_start`` also the
    start box (x, y, sin yaw, cos yaw) and the start posture's joint positions (7, rad), 15 values in all.

    The random start is that of [4]'s ``fancy/BoxPushingRandomInit{Dense,TemporalSparse,
    TemporalSpatialSparse}-v0`` (``fancy_gym/envs/__init__.py``: the box-pushing envs with
    ``random_init=True``), the task of TCE's box-pushing experiments [2]
    (``mprl/config/box_push_random_init/{tcp,bbrl}/entire/*.yaml`` of ALRhub's TCE_RL).
    ``BoxPushingEnvBase.reset_model`` and ``sample_context`` in
    ``fancy_gym/envs/mujoco/box_pushing/box_pushing_env.py`` draw the box pose first, then the goal,
    both uniform in ``BOX_POS_BOUND`` (the ranges above) with the same 0.3 m resampling, and put the arm
    by IK (``calculateOfflineIK``) with its TCP 0.15 m above the box origin, pointing down, and no
    settling; its context (``context_mask`` in ``mp_wrapper.py``) is the start joint positions (7),
    the box position (3) and quaternion (4) and the goal position (3) and quaternion (4).  Deliberate
    differences: the context writes each planar pose as (x, y, sin yaw, cos yaw), the same information
    in 8 values instead of 14 (the heights are constant, and a yaw's quaternion changes sign across
    yaw = 0 for the same pose where sin/cos are continuous); the IK fixes only the rod axis (the rod
    is round) and leaves the hand's yaw to the null space, where [4] also fixes the hand's yaw; the
    settling above (the box starts in its contact equilibrium with the table); and a start pose whose IK fails would be redrawn (it converges over the whole
    region: tests/tasks/test_box_pushing.py), where [4] starts from its IK's last iterate.  [4]'s
    ``rot_to_quat(theta, z)`` is (sin theta/2, 0, 0, cos theta/2) in MuJoCo's (w, x, y, z), a yaw of
    pi - theta: uniform as ours.

    Observation (31): joint pos (7, rad), joint vel (7, rad/s), box pos (3, m), box quat (4, w x y z),
    goal pos (3), goal quat (4), rod tip pos (3).

    Rewards (``reward=``): "dense", "temporal_sparse", "temporal_spatial_sparse", see
    :mod:`tasks.box_pushing.rewards`.  Success: at the last step d < 0.05 m and r < 0.5 rad.
    Episode metrics: ``energy`` = sum over steps and joints of |tau (q_{t+1} - q_t)| (J, the motors'
    absolute mechanical work) and ``jerk`` = mean squared third finite difference of the joint
    positions ((rad/s^3)^2).

    Physical instability (non-finite or huge state, MuJoCo's bad-qpos/qvel/qacc/ctrl or full-buffer
    warnings) ends that episode: reward -1000 at that step and 0 afterwards, ``done`` from that step
    on, ``unstable=True``, and the state is rolled back to the last finite one; the batch continues.
    A desired position or velocity (or "pd" action) that is NaN, inf or beyond :data:`HUGE_VALUE` in
    magnitude (extreme MP weights) ends its episode the same way at its step, before any torque of it
    is applied; of such a request, the outputs ``pos_des`` / ``vel_des`` keep what float32 can hold and
    report the held joint positions and zero velocity for the rest, so every output stays finite.
    The other episodes of the batch are bit for bit what they are without the failing one.

    Differences to [4]: the rod tip is 0.30 m below the flange (fancy_gym: 0.195 m) and the arm's base
    stands at x = 0.05 m (fancy_gym: 0.16 m), because with fancy_gym's base the rod-down start is out
    of reach for boxes within ~0.22 m of the base (e.g. at (0.3, 0)); the rod tilt is the angle of the
    rod axis to the vertical (see :mod:`tasks.box_pushing.rewards`); the rod's end starts 3 cm above the
    box's base plate (fancy_gym: 2 cm, its TCP 0.15 m above the box origin and the rod 0.12 m past
    it); torque limits are Franka's 87/12 N m (fancy_gym clips at 90/12 N m); the instability penalty
    is -1000 (fancy_gym: -50).

    Args:
        batch_size (sequence of int): ``[N]``, number of parallel episodes.
        reward (str): reward type, one of ``("dense", "temporal_sparse", "temporal_spatial_sparse")``.
        random_start (bool): random start box pose instead of the fixed one.
        seed (int): seed of the start/goal sampling; the same seed gives identical episodes.
        num_threads (int, optional): worker threads for the physics (default: CPU count, at most N).
        action_mode (str): step-level action, "pd" (desired joint pos and vel, [N, 14]) or
            "torque" (joint torques, [N, 7], N m; no gravity compensation is added, and the rewards'
            effort term is charged on the torque beyond it, tau - b).  :meth:`run_episodes` always
            uses the PD controller.
        clip_torque (bool): clip "torque"-mode actions to the torque limits.
        settle_steps (int): control steps of settling after the IK reset.
        device: torch device of the outputs.
        shard (tuple of int, optional): ``(offset, total)``: these ``N`` episodes are rows ``offset ..`` of
            a batch of ``total`` (see :mod:`tasks.sharding`); full resets draw the whole batch's start
            and goal poses and solve the whole batch's start postures (``batch_contexts`` holds them
            with ``random_start``), and settle only this shard's episodes.
        change (str): ``"none"``, or ``"friction"`` / ``"mass"``: the box's sliding friction or mass changes
            at a random control step of each episode (:mod:`tasks.box_pushing.change`); episodes then also
            return ``change_time`` (s) and ``change_factor``.
        change_steps (tuple of int): the control steps (first, last) the change is drawn from.
        change_factor (tuple of float): the range (low, high) of its multiplier, drawn log-uniformly.

    Examples:
        >>> env = BoxPushingEnv(batch_size=[4], reward="dense", seed=0)
        >>> td = env.reset()
        >>> pos = td["init_pos"][:, None].expand(4, env.num_steps, 7)
        >>> out = env.run_episodes(pos, torch.zeros_like(pos))
        >>> out["reward"].shape
        torch.Size([4, 100])

    References:
        [1] F. Otto et al., "Deep Black-Box Reinforcement Learning with Movement Primitives", CoRL 2022.
        [2] G. Li et al., "Open the Black Box: Step-based Policy Updates for Temporally-Correlated
            Episodic Reinforcement Learning", ICLR 2024.
        [3] G. Li et al., "BMP: Bridging the Gap between B-Spline and Movement Primitives", 2024.
        [4] ALRhub/fancy_gym, ``fancy_gym/envs/mujoco/box_pushing``.
    """

    #: what erl may use beyond tasks.protocol.EpisodicTask (re-planning also needs action_mode="pd")
    capabilities = TaskCapabilities(shardable=True, replannable=True, joint_vel_limits=True, joint_acc_limits=True,
                                    renderable=True, bodies=True, step_summaries=True)
    num_dof = NUM_DOF
    #: the Panda's joint velocity limits (rad/s, Franka's datasheet)
    joint_vel_limits = tuple(float(v) for v in QD_MAX)
    #: the Panda's joint acceleration limits (rad/s², Franka's datasheet; bounded with algo.bound_acc)
    joint_acc_limits = tuple(float(v) for v in QDD_MAX)
    num_steps = NUM_STEPS
    dt = CONTROL_DT
    duration = NUM_STEPS * CONTROL_DT
    obs_dim = OBS_DIM
    #: what the rollout loggers draw besides the bodies (erl.logging's render_spec): the rod tip's path
    #: (the box and the goal are bodies, drawn with their geoms)
    render_spec = {
        "frames": {"box": {"position": "box_pos", "orientation": "box_quat"}},
        "targets": {"goal": {"position": "goal_pos", "orientation": "goal_quat"}},
        "paths": {"rod_tip": "rod_tip_pos"},
    }

    def __init__(
        self,
        batch_size: Sequence[int] = (1,),
        reward: str = "dense",
        random_start: bool = False,
        seed: int = 0,
        num_threads: int | None = None,
        action_mode: str = "pd",
        clip_torque: bool = True,
        settle_steps: int = 5,
        device: str | torch.device = "cpu",
        shard: tuple[int, int] | None = None,
        change: str = "none",
        change_steps: tuple[int, int] = (20, 70),
        change_factor: tuple[float, float] = (0.2, 0.5),
    ):
        batch_size = self._check_batch_size(batch_size)
        if change not in CHANGES:
            raise ValueError(f"change must be one of {list(CHANGES)}, got {change!r}")
        if reward not in R.REWARD_TYPES:
            raise ValueError(f"reward must be one of {R.REWARD_TYPES}, got {reward!r}")
        if action_mode not in ACTION_MODES:
            raise ValueError(f"action_mode must be one of {ACTION_MODES}, got {action_mode!r}")
        if num_threads is not None and (not isinstance(num_threads, int) or num_threads < 1):
            raise ValueError(f"num_threads must be a positive int or None, got {num_threads!r}")
        if not isinstance(settle_steps, int) or settle_steps < 0:
            raise ValueError(f"settle_steps must be a non-negative int, got {settle_steps!r}")
        super().__init__(batch_size=batch_size, device=device)
        self.reward_type = reward
        self.random_start = bool(random_start)
        self.action_mode = action_mode
        self.clip_torque = bool(clip_torque)
        self.settle_steps = settle_steps
        self.context_dim = 15 if self.random_start else 4
        self.control_times = self.dt * torch.arange(1, NUM_STEPS + 1, dtype=torch.float32)

        self.model = load_model()
        if not self.clip_torque:
            # Let "torque"-mode actions through the actuators unclamped (for stress tests).
            self.model.actuator_ctrllimited[:] = 0
            self.model.actuator_forcelimited[:] = 0
        self._idx = SceneIndex.of(self.model)
        self.num_envs = n = batch_size[0]
        self.episode_offset, self.episodes_total = check_shard(shard, n)
        self._datas = [mujoco.MjData(self.model) for _ in range(n)]
        #: each env's model: the one shared model here; a variant that changes an env's physics during its
        #: episode (tasks.box_pushing.change) holds copies
        self._models = [self.model] * n
        self._change = None
        if change != "none":
            self._change = PhysicsChange(self.model, n, self._idx.box_body, change, change_steps, change_factor, NUM_STEPS)
            self._models = self._change.models
        self._state_size = mujoco.mj_stateSize(self.model, _STATE_SPEC)
        self.body_names = [self.model.body(b).name for b in range(self.model.nbody)]
        threads = min(os.cpu_count() or 1, n) if num_threads is None else min(num_threads, n)
        self.num_threads = threads
        self._pool = ThreadPoolExecutor(threads) if threads > 1 else None
        self._batch: Batch | None = None  # the episodes' mujoco.batch.Batch, made on first use
        #: envs whose state is in the batch, not in their MjData: those mid-episode (step() or run_episodes)
        self._in_batch = np.zeros(n, dtype=bool)
        self._warn0 = np.zeros((n, len(_BAD_WARNINGS)), dtype=np.int64)  # warnings before an env entered it

        self._goal_pos = np.zeros((n, 3))
        self._goal_quat = np.zeros((n, 4))
        self._start = np.zeros((n, 3))  # box start x, y, yaw
        self._start_posture_q = np.zeros((n, NUM_DOF))  # IK start posture (the random-start context's joints)
        self._init_pos = np.zeros((n, NUM_DOF))
        self._init_vel = np.zeros((n, NUM_DOF))
        self._t = np.zeros(n, dtype=np.int64)
        # the episode so far for episode_summary(): joint positions [N, T + 1, 7], applied torques [N, T, 7]
        self._hist_q = np.zeros((n, NUM_STEPS + 1, NUM_DOF))
        self._hist_tau = np.zeros((n, NUM_STEPS, NUM_DOF))
        self._unstable = np.zeros(n, dtype=bool)
        self._fresh = np.zeros(n, dtype=bool)
        self._fixed_state = None  # cached settled physics state for the fixed start
        #: contexts of the whole batch at the last full reset (tasks.sharding)
        self.batch_contexts = torch.zeros(self.episodes_total, self.context_dim, device=self.device)
        self._make_specs()
        self._set_seed(seed)

    # ------------------------------------------------------------------ validation helpers
    @staticmethod
    def _check_batch_size(batch_size) -> torch.Size:
        try:
            size = torch.Size(batch_size)
        except (TypeError, ValueError):
            raise ValueError(f"batch_size must be a 1-D size like [N], got {batch_size!r}") from None
        if len(size) != 1 or size[0] < 1:
            raise ValueError(f"batch_size must be 1-D with N >= 1, like [64]; got {list(size)}")
        return size

    def _as_array(self, x, name: str, shape: tuple) -> np.ndarray:
        if isinstance(x, torch.Tensor):
            x = x.detach().cpu().numpy()
        x = np.asarray(x, dtype=np.float64)
        if x.shape != shape:
            raise ValueError(f"{name} must have shape {list(shape)}, got {list(x.shape)}")
        return x  # NaN, inf or huge entries end their episode (run_episodes, _step_batch), not the batch

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        n = self.num_envs
        shape = (n,)
        self.observation_spec = Composite(
            observation=Unbounded(shape=(n, OBS_DIM), dtype=torch.float32),
            context=Unbounded(shape=(n, self.context_dim), dtype=torch.float32),
            init_pos=Unbounded(shape=(n, NUM_DOF), dtype=torch.float32),
            init_vel=Unbounded(shape=(n, NUM_DOF), dtype=torch.float32),
            shape=shape,
        )
        if self.action_mode == "pd":
            low = np.concatenate([Q_MIN, -QD_MAX])
            high = np.concatenate([Q_MAX, QD_MAX])
        else:
            low, high = -TAU_MAX, TAU_MAX
        self.action_spec = Bounded(
            low=torch.as_tensor(low, dtype=torch.float32).expand(n, len(low)).clone(),
            high=torch.as_tensor(high, dtype=torch.float32).expand(n, len(high)).clone(),
            shape=(n, len(low)), dtype=torch.float32,
        )
        self.reward_spec = Unbounded(shape=(n, 1), dtype=torch.float32)
        self.done_spec = Composite(
            done=Categorical(2, shape=(n, 1), dtype=torch.bool),
            terminated=Categorical(2, shape=(n, 1), dtype=torch.bool),
            truncated=Categorical(2, shape=(n, 1), dtype=torch.bool),
            shape=shape,
        )

    def _set_seed(self, seed: int | None) -> int | None:
        self._seed = seed
        self._rng = np.random.default_rng(seed)
        return seed

    # ------------------------------------------------------------------ rendering hook
    def render_geoms(self) -> list[dict]:
        """Drawable geoms (see :func:`tasks.box_pushing.model.render_geoms`); ``body`` names index
        :attr:`body_names` (``"world"`` is the identity frame)."""
        return render_geoms(self.model)

    # ------------------------------------------------------------------ reset
    def _sample_region(self, k: int) -> np.ndarray:
        lo, hi = BOX_REGION
        return self._rng.uniform(lo, hi, size=(k, 3))

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(self.num_envs).cpu().numpy().astype(bool)
        envs = np.arange(self.num_envs) if mask is None else np.flatnonzero(mask)
        if envs.size:
            self._reset_envs(envs)
        out = self._reset_output()
        if envs.size == self.num_envs and self.episodes_total == self.num_envs:
            self.batch_contexts = out["context"].clone()
        return out

    def _reset_envs(self, envs: np.ndarray) -> None:
        if self._change is not None:
            for i in envs:  # the scene's values back before settling
                self._change.restore(int(i))
        self._reset_scene(envs)
        if self._change is not None:  # drawn after the goals: the streams of change="none" are untouched
            sharded = self.episodes_total != self.num_envs
            rows = slice(self.episode_offset, self.episode_offset + envs.size) if sharded else None
            self._change.draw(self._rng, envs, self.episodes_total if sharded else envs.size, rows)

    def _reset_scene(self, envs: np.ndarray) -> None:
        k = envs.size
        sharded = self.episodes_total != self.num_envs
        if sharded and k != self.num_envs:
            raise ValueError(f"a shard (episodes {self.episode_offset}.. of {self.episodes_total}) resets all its "
                             f"{self.num_envs} episodes at once, got {k}")
        m = self.episodes_total if sharded else k  # a shard draws the goals of the whole batch
        if self.random_start:
            starts = self._sample_region(m)
            q_ik = self._start_posture(starts)  # may resample a start whose IK fails
        else:
            starts = np.broadcast_to(FIXED_START, (m, 3)).copy()
        goals = self._sample_region(m)
        far = np.linalg.norm(goals[:, :2] - starts[:, :2], axis=1) >= MIN_GOAL_DISTANCE
        while not far.all():
            goals[~far] = self._sample_region(int((~far).sum()))
            far = np.linalg.norm(goals[:, :2] - starts[:, :2], axis=1) >= MIN_GOAL_DISTANCE
        goal_pos = np.column_stack([goals[:, :2], np.full(m, BOX_REST_Z)])
        goal_quat = _yaw_quat(goals[:, 2])
        if sharded:
            # A start posture is the IK of its episode's start pose (no simulation): the shard solves
            # every episode's for batch_contexts and settles only its own.
            self.batch_contexts = self._tensor(self._context_of(goal_pos, goal_quat, starts,
                                                                q_ik if self.random_start else None))
            rows = slice(self.episode_offset, self.episode_offset + k)
            starts, goal_pos, goal_quat = starts[rows], goal_pos[rows], goal_quat[rows]
            if self.random_start:
                q_ik = q_ik[rows]
        self._start[envs] = starts
        self._goal_pos[envs] = goal_pos
        self._goal_quat[envs] = goal_quat

        if self.random_start:
            self._start_posture_q[envs] = q_ik
            self._parallel(envs, self._settle_chunk, q_ik_all=dict(zip(envs.tolist(), q_ik)))
        else:
            if self._fixed_state is None:  # settle once; the goal (a mocap marker) has no physics
                q_ik = self._start_posture(starts[:1])
                self._parallel(envs[:1], self._settle_chunk, q_ik_all={int(envs[0]): q_ik[0]})
                self._fixed_state = np.empty(self._state_size)
                mujoco.mj_getState(self.model, self._datas[envs[0]], self._fixed_state, _STATE_SPEC)
            for i in envs:
                d = self._datas[i]
                mujoco.mj_resetData(self.model, d)
                mujoco.mj_setState(self.model, d, self._fixed_state, _STATE_SPEC)
                d.time = 0.0
        for i in envs:
            d = self._datas[i]
            d.mocap_pos[self._idx.goal_mocap] = self._goal_pos[i]
            d.mocap_quat[self._idx.goal_mocap] = self._goal_quat[i]
            mujoco.mj_forward(self.model, d)
            self._init_pos[i] = d.qpos[:NUM_DOF]
            self._init_vel[i] = d.qvel[:NUM_DOF]
        self._hist_q[envs] = self._init_pos[envs, None]
        self._hist_tau[envs] = 0.0
        self._t[envs] = 0
        self._unstable[envs] = False
        self._fresh[envs] = True
        self._in_batch[envs] = False  # the MjData hold the reset state (the batch's rows are stale)

    def _start_posture(self, starts: np.ndarray) -> np.ndarray:
        """IK start postures for box poses ``starts`` [k, 3]; resamples poses whose IK fails."""
        tips = np.column_stack([starts[:, :2], np.full(len(starts), TIP_HEIGHT)])
        q, ok = solve_ik(tips, rng=np.random.default_rng(0))
        for _ in range(20):
            if ok.all():
                break
            if not self.random_start:
                break
            bad = np.flatnonzero(~ok)
            starts[bad] = self._sample_region(bad.size)
            tips[bad] = np.column_stack([starts[bad, :2], np.full(bad.size, TIP_HEIGHT)])
            q[bad], ok[bad] = solve_ik(tips[bad], rng=np.random.default_rng(1))
        if not ok.all():
            raise RuntimeError(f"inverse kinematics failed for box start poses {starts[~ok].tolist()}")
        return q

    def _settle_chunk(self, chunk: np.ndarray, q_ik_all: dict) -> None:
        m = self.model
        box_q, box_v = self._idx.box_qpos, self._idx.box_qvel
        for i in chunk:
            d = self._datas[i]
            mujoco.mj_resetData(m, d)
            d.qpos[:NUM_DOF] = q_ik_all[int(i)]
            x, y, yaw = self._start[i]
            d.qpos[box_q:box_q + 3] = (x, y, BOX_REST_Z)
            d.qpos[box_q + 3:box_q + 7] = _yaw_quat(np.asarray(yaw))
            d.qvel[box_v:box_v + 6] = 0.0
            q_des = d.qpos[:NUM_DOF].copy()
            for _ in range(self.settle_steps):
                mujoco.mj_step1(m, d)
                d.ctrl[:] = _pd_torque(q_des, 0.0, d.qpos[:NUM_DOF], d.qvel[:NUM_DOF], d.qfrc_bias[:NUM_DOF])[1]
                mujoco.mj_step2(m, d)
                mujoco.mj_step(m, d, nstep=NUM_SUBSTEPS - 1)
            d.time = 0.0

    def _reset_output(self) -> TensorDictBase:
        n = self.num_envs
        obs = np.empty((n, OBS_DIM))
        for i in range(n):
            obs[i] = self._observe(self._datas[i], i)
        return TensorDict(
            {
                "observation": self._tensor(obs),
                "context": self._tensor(self._context()),
                "init_pos": self._tensor(self._init_pos),
                "init_vel": self._tensor(self._init_vel),
                "done": torch.zeros(n, 1, dtype=torch.bool, device=self.device),
                "terminated": torch.zeros(n, 1, dtype=torch.bool, device=self.device),
                "truncated": torch.zeros(n, 1, dtype=torch.bool, device=self.device),
            },
            batch_size=self.batch_size, device=self.device,
        )

    def _context(self) -> np.ndarray:
        return self._context_of(self._goal_pos, self._goal_quat, self._start, self._start_posture_q)

    def _context_of(self, goal_pos, goal_quat, start, posture) -> np.ndarray:
        gyaw = 2.0 * np.arctan2(goal_quat[:, 3], goal_quat[:, 0])
        ctx = [goal_pos[:, :2], np.sin(gyaw)[:, None], np.cos(gyaw)[:, None]]
        if self.random_start:
            syaw = start[:, 2]
            ctx += [start[:, :2], np.sin(syaw)[:, None], np.cos(syaw)[:, None], posture]
        return np.concatenate(ctx, axis=1)

    def _tensor(self, x: np.ndarray, dtype=torch.float32) -> torch.Tensor:
        return torch.as_tensor(np.ascontiguousarray(x), dtype=dtype, device=self.device)

    def _observe(self, d: mujoco.MjData, i: int) -> np.ndarray:
        """Observation of env ``i`` from kinematics that are up to date in ``d``."""
        return self._observations(d.qpos[None], d.qvel[None], d.site_xpos[None], np.array([i]))[0]

    def _observations(self, qpos: np.ndarray, qvel: np.ndarray, site_xpos: np.ndarray, envs: np.ndarray) -> np.ndarray:
        """Observations ``[k, OBS_DIM]`` of ``envs`` from their ``qpos``, ``qvel`` and ``site_xpos`` rows."""
        bq = self._idx.box_qpos
        return np.concatenate([
            qpos[:, :NUM_DOF], qvel[:, :NUM_DOF], qpos[:, bq:bq + 7], self._goal_pos[envs], self._goal_quat[envs],
            site_xpos[:, self._idx.rod_tip_site],
        ], axis=1)

    # ------------------------------------------------------------------ threading
    def _parallel(self, envs: np.ndarray, fn, **kwargs) -> None:
        chunks = [c for c in np.array_split(envs, min(self.num_threads, envs.size)) if c.size]
        if self._pool is None or len(chunks) == 1:
            for c in chunks:
                fn(c, **kwargs)
            return
        for f in [self._pool.submit(fn, c, **kwargs) for c in chunks]:
            f.result()

    # ------------------------------------------------------------------ episodic hot path
    def episode_spec(self) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
        """Shape (per episode) and dtype of every key :meth:`run_episodes` returns, without running one."""
        T, D, B, f, b = NUM_STEPS, NUM_DOF, self.model.nbody, torch.float32, torch.bool
        spec = {"observation": ((T + 1, OBS_DIM), f), "reward": ((T,), f), "done": ((T,), b), "pos": ((T + 1, D), f),
                "vel": ((T + 1, D), f), "pos_des": ((T, D), f), "vel_des": ((T, D), f), "action": ((T, D), f),
                "pd_torque": ((T, D), f), "episode_return": ((), f), "success": ((), b), "unstable": ((), b),
                "context": ((self.context_dim,), f), "box_pos": ((T + 1, 3), f), "box_quat": ((T + 1, 4), f),
                "goal_pos": ((3,), f), "goal_quat": ((4,), f), "rod_tip_pos": ((T + 1, 3), f),
                "rod_axis_z": ((T + 1,), f), "body_pos": ((T + 1, B, 3), f), "body_quat": ((T + 1, B, 4), f)}
        spec.update({k: ((), f) for k in ("final_pos_error", "final_rot_error", "energy", "jerk")})
        if self._change is not None:
            spec.update({"change_time": ((), f), "change_factor": ((), f)})
        return spec

    def run_episodes(self, pos_des, vel_des) -> TensorDictBase:
        """Track desired joint trajectories for whole episodes, all envs in parallel.

        Args:
            pos_des (torch.Tensor | np.ndarray): desired joint positions [N, T, 7] (rad) at
                :attr:`control_times`.
            vel_des (torch.Tensor | np.ndarray): desired joint velocities [N, T, 7] (rad/s).

        Returns:
            TensorDict [N] with the keys of ``docs/interfaces.md`` (``observation``, ``reward``,
            ``done``, ``pos``, ``vel``, ``pos_des``, ``vel_des``, ``action`` (applied torque, N m),
            ``episode_return``, ``success``, ``unstable``, ``context``, ``box_pos``, ``box_quat``,
            ``goal_pos``, ``goal_quat``, ``rod_tip_pos``, ``final_pos_error``, ``final_rot_error``,
            ``energy``, ``jerk``, ``body_pos``, ``body_quat``) plus ``pd_torque`` [N, T, 7] (the
            +-10 N m PD part a) and ``rod_axis_z`` [N, T + 1].

        An episode whose desired trajectory is NaN, inf or huge (:data:`HUGE_VALUE`) at some step fails
        there, as a physics failure (see the class docstring); only shapes are refused.
        """
        n, T, D = self.num_envs, NUM_STEPS, NUM_DOF
        pos_des = self._as_array(pos_des, "pos_des", (n, T, D))
        vel_des = self._as_array(vel_des, "vel_des", (n, T, D))
        if not self._fresh.all():
            raise RuntimeError("run_episodes() needs freshly reset envs: call reset() first "
                               f"(envs {np.flatnonzero(~self._fresh).tolist()} have already stepped)")
        B = self.model.nbody
        buf = {
            "qpos": np.zeros((n, T + 1, self.model.nq)), "qvel": np.zeros((n, T + 1, self.model.nv)),
            "body_pos": np.zeros((n, T + 1, B, 3)), "body_quat": np.zeros((n, T + 1, B, 4)),
            "tau": np.zeros((n, T, D)), "a": np.zeros((n, T, D)),
            "bad_step": np.full(n, -1, dtype=np.int64),
        }
        extreme = ~(np.abs(pos_des) < HUGE_VALUE) | ~(np.abs(vel_des) < HUGE_VALUE)  # [N, T, D]
        step_bad = extreme.any(axis=2)
        first_bad = np.where(step_bad.any(axis=1), step_bad.argmax(axis=1), T)  # T: none
        # The entries from an episode's first extreme step on are never tracked (it fails there):
        # zeros keep NaN and inf out of the PD law's arithmetic.
        self._track(np.where(extreme, 0.0, pos_des), np.where(extreme, 0.0, vel_des), buf, first_bad)
        self._fresh[:] = False
        self._t[:] = T
        self._hist_q[:], self._hist_tau[:] = buf["qpos"][..., :D], buf["tau"]
        # What float32 cannot hold of a request is reported as the held state (the joints' positions
        # from the failing step on, zero velocity): such entries only exist from that step on.
        held = ~(np.abs(pos_des) <= _F32_MAX)
        pos_des = np.where(held, buf["qpos"][:, :T, :D], pos_des)
        vel_des = np.where(~(np.abs(vel_des) <= _F32_MAX), 0.0, vel_des)
        return self._episode_output(buf, pos_des, vel_des)

    def _episode_batch(self) -> Batch:
        """The :class:`mujoco.batch.Batch` that runs the envs' episodes: one persistent ``MjData`` per
        env, stepped on :attr:`num_threads` threads in C (made on first use)."""
        if self._batch is None:
            b = Batch(self.model, self.num_envs, nthread=self.num_threads, persistent=True)
            # live (num_envs, ...) views: state fields are the rows, derived ones are refreshed after each call
            self._batch_views = {k: b.bind(k) for k in ("qpos", "qvel", "ctrl", "xpos", "xquat", "xmat", "site_xpos",
                                                        "qfrc_bias")}
            self._batch = b
        return self._batch

    def _track(self, pos_des: np.ndarray, vel_des: np.ndarray, buf: dict, first_bad: np.ndarray) -> None:
        """Whole episodes of every env: the PD law, once per control step for all envs in numpy, and
        the control step's substeps in C for all envs at once (``mujoco.batch``, the GIL released).

        MuJoCo's batch is bit-identical to a loop of ``mj_step1`` / ``mj_step2`` over one ``MjData``
        per env (what this replaced; tests/tasks/test_box_pushing.py compares with such a loop): each
        env's integration state is loaded from its ``MjData``, ``step(..., stage=mjSTAGE_VEL)`` leaves
        the kinematics and bias forces of the new state (as ``mj_step1``) and continues from them, and
        the final states go back to the ``MjData`` for the step-level API. Kept in Python, not C,
        because the feedback law needs the state of every control step.

        ``first_bad`` [N]: the control step at whose start each env fails before applying any torque
        (its desired trajectory is extreme there), ``T`` for none.
        """
        n, T, D = self.num_envs, NUM_STEPS, NUM_DOF
        envs = np.arange(n)
        self._enter_batch(envs)
        b, v = self._batch, self._batch_views
        qpos, qvel, body_pos, body_quat = buf["qpos"], buf["qvel"], buf["body_pos"], buf["body_quat"]
        alive, raised, ids = np.ones(n, dtype=bool), np.zeros(n, dtype=bool), None
        for t in range(T + 1):
            rows = slice(None) if ids is None else ids  # a failed env holds its last state (_fail)
            qpos[rows, t], qvel[rows, t] = v["qpos"][rows], v["qvel"][rows]
            body_pos[rows, t], body_quat[rows, t] = v["xpos"][rows], v["xquat"][rows]
            if t > 0:
                # Instability during step t - 1: non-finite or huge state (NaN fails the comparisons),
                # or MuJoCo's warnings (their counters only grow, so checking them at the end suffices).
                huge = ~((np.abs(qpos[:, t]).max(axis=1) < HUGE_VALUE) & (np.abs(qvel[:, t]).max(axis=1) < HUGE_VALUE))
                bad = huge | raised
                if t == T:
                    bad |= ((b.warning[:, _BAD_WARNINGS, 1] + self._warn0) > 0).any(axis=1)
                bad &= alive
                if bad.any():
                    for k in np.flatnonzero(bad):
                        self._in_batch[k] = False  # _fail restores its MjData
                        self._fail(self._datas[k], int(k), t - 1, buf)
                    alive &= ~bad
                    ids = np.flatnonzero(alive)
            if t == T:
                break
            hit = alive & (first_bad == t)
            if hit.any():  # an untrackable desired state at step t: failed at t, held from t on
                for k in np.flatnonzero(hit):
                    self._in_batch[k] = False
                    self._fail(self._datas[k], int(k), t, buf)
                alive &= ~hit
                ids = np.flatnonzero(alive)
            if ids is not None and ids.size == 0:
                break
            if self._change is not None and np.any(self._change.step == t):
                self._on_control_step(t, envs)
                b.set_models(self._models)  # the batch reads the edited models again
            # PD torque, once per control step, held for the substeps (as fancy_gym).
            a, tau = _pd_torque(pos_des[:, t], vel_des[:, t], qpos[:, t, :D], qvel[:, t, :D], v["qfrc_bias"][:, :D])
            if not alive.all():
                a[~alive] = 0.0  # finished (unstable) envs apply nothing
                tau[~alive] = 0.0
            buf["a"][:, t], buf["tau"][:, t] = a, tau
            v["ctrl"][:] = tau
            try:
                b.step(ids, nstep=NUM_SUBSTEPS, stage=_STAGE_VEL)
            except SimulationError as err:  # MuJoCo raised in these envs; they kept their state at t
                raised[err.ids] = True
        self._leave_batch(envs)  # the final states back into the MjData, for the step-level API

    def _on_control_step(self, t: int, envs: np.ndarray) -> None:
        """Called at the start of control step ``t`` of ``envs`` (one thread's), before their torques
        are computed: where the box's physics changes (``change=``)."""
        if self._change is not None:
            self._change.apply(t, envs)

    def _fail(self, d: mujoco.MjData, i: int, t: int, buf) -> None:
        """Env ``i`` became unstable during control step ``t``: roll back to the state at ``t`` and
        hold it for the rest of the episode."""
        buf["bad_step"][i] = t
        for key in ("qpos", "qvel", "body_pos", "body_quat"):
            buf[key][i, t + 1:] = buf[key][i, t]
        buf["tau"][i, t + 1:] = 0.0
        buf["a"][i, t + 1:] = 0.0
        self._restore(d, i, buf["qpos"][i, t], buf["qvel"][i, t])

    def _restore(self, d: mujoco.MjData, i: int, qpos: np.ndarray, qvel: np.ndarray) -> None:
        m = self._models[i]
        mujoco.mj_resetData(m, d)  # also clears the warnings
        d.qpos[:] = qpos
        d.qvel[:] = qvel
        d.mocap_pos[self._idx.goal_mocap] = self._goal_pos[i]
        d.mocap_quat[self._idx.goal_mocap] = self._goal_quat[i]
        mujoco.mj_forward(m, d)

    def _episode_output(self, buf, pos_des, vel_des) -> TensorDictBase:
        n, T, D = self.num_envs, NUM_STEPS, NUM_DOF
        bq = self._idx.box_qpos
        pos, vel = buf["qpos"][..., :D], buf["qvel"][..., :D]
        box = buf["qpos"][..., bq:bq + 7]
        box_pos, box_quat = box[..., :3], box[..., 3:]
        rod_pos = buf["body_pos"][:, :, self._idx.rod_body]
        rod_quat = buf["body_quat"][:, :, self._idx.rod_body]
        tip = rod_pos + _quat_rotate(rod_quat, self.model.site_pos[self._idx.rod_tip_site])
        x, y = rod_quat[..., 1], rod_quat[..., 2]
        rodz = 1.0 - 2.0 * (x * x + y * y)  # world z component of the rod's z axis
        goal_pos = np.broadcast_to(self._goal_pos[:, None], (n, T, 3))
        goal_quat = np.broadcast_to(self._goal_quat[:, None], (n, T, 4))
        is_last = np.zeros((n, T), dtype=bool)
        is_last[:, -1] = True
        reward = R.compute_reward(
            self.reward_type, qpos=pos[:, 1:], qvel=vel[:, 1:], box_pos=box_pos[:, 1:],
            box_quat=box_quat[:, 1:], goal_pos=goal_pos, goal_quat=goal_quat, rod_tip_pos=tip[:, 1:],
            rod_axis_z=rodz[:, 1:], pd_torque=buf["a"], is_last=is_last,
        )
        done = is_last.copy()
        bad = buf["bad_step"]
        unstable = bad >= 0
        for i in np.flatnonzero(unstable):
            reward[i, bad[i]] = R.UNSTABLE_PENALTY
            reward[i, bad[i] + 1:] = 0.0
            done[i, bad[i]:] = True
        self._unstable |= unstable
        final_pos_err = np.linalg.norm(box_pos[:, -1] - self._goal_pos, axis=-1)
        final_rot_err = R.rotation_distance(box_quat[:, -1], self._goal_quat)
        success = R.is_success(box_pos[:, -1], box_quat[:, -1], self._goal_pos, self._goal_quat) & ~unstable
        obs = np.concatenate([
            pos, vel, box, np.broadcast_to(self._goal_pos[:, None], (n, T + 1, 3)),
            np.broadcast_to(self._goal_quat[:, None], (n, T + 1, 4)), tip,
        ], axis=-1)
        f = self._tensor
        extra = {}
        if self._change is not None:
            extra = {"change_time": f(self._change.step * CONTROL_DT), "change_factor": f(self._change.value)}
        return TensorDict(
            {
                **extra,
                "observation": f(obs),
                "reward": f(reward),
                "done": f(done, torch.bool),
                "pos": f(pos),
                "vel": f(vel),
                "pos_des": f(pos_des),
                "vel_des": f(vel_des),
                "action": f(buf["tau"]),
                "pd_torque": f(buf["a"]),
                "episode_return": f(reward.sum(axis=1)),
                "success": f(success, torch.bool),
                "unstable": f(unstable, torch.bool),
                "context": f(self._context()),
                "box_pos": f(box_pos),
                "box_quat": f(box_quat),
                "goal_pos": f(self._goal_pos),
                "goal_quat": f(self._goal_quat),
                "rod_tip_pos": f(tip),
                "rod_axis_z": f(rodz),
                "final_pos_error": f(final_pos_err),
                "final_rot_error": f(final_rot_err),
                "energy": f(R.episode_energy(buf["tau"], pos)),
                "jerk": f(R.episode_jerk(pos, self.dt)),
                "body_pos": f(buf["body_pos"]),
                "body_quat": f(buf["body_quat"]),
            },
            batch_size=self.batch_size, device=self.device,
        )

    # ------------------------------------------------------------------ step-level API
    def _gather(self, field: str) -> np.ndarray:
        """``[N, ...]``: an ``MjData`` field of every env now, from the batch for the envs that are
        mid-episode there (:meth:`_step`), from their ``MjData`` for the others."""
        if not self._in_batch.any():
            return np.stack([getattr(d, field) for d in self._datas])
        out = self._batch_views[field].copy()
        for i in np.flatnonzero(~self._in_batch):
            out[i] = getattr(self._datas[i], field)
        return out

    def joint_state(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The measured joint positions and velocities now, ``[N, 7]`` each (rad, rad/s), in the
        physics' float64: where a re-planned MP starts (erl.collect.replanning_env)."""
        q, v = self._gather("qpos")[:, :NUM_DOF], self._gather("qvel")[:, :NUM_DOF]
        return torch.as_tensor(q.copy(), device=self.device), torch.as_tensor(v.copy(), device=self.device)

    def render_state(self) -> dict[str, torch.Tensor]:
        """The current state's keys of :attr:`render_spec` and the bodies' poses, ``[N, ...]`` each, as
        :meth:`run_episodes` returns them per state: for episodes run through ``step`` (replanning)."""
        bq, f = self._idx.box_qpos, self._tensor
        box = self._gather("qpos")[:, bq:bq + 7]
        return {"body_pos": f(self._gather("xpos")), "body_quat": f(self._gather("xquat")),
                "box_pos": f(box[:, :3]), "box_quat": f(box[:, 3:]),
                "rod_tip_pos": f(self._gather("site_xpos")[:, self._idx.rod_tip_site])}

    def render_static(self) -> dict[str, torch.Tensor]:
        """The episode's fixed keys of :attr:`render_spec` (the goal pose), ``[N, ...]`` each."""
        return {"goal_pos": self._tensor(self._goal_pos), "goal_quat": self._tensor(self._goal_quat)}

    def success(self) -> torch.Tensor:
        """``[N]`` bool: the success test of an episode's last step on the state now (box within 0.05 m
        and 0.5 rad of the goal pose) and no instability so far."""
        bq = self._idx.box_qpos
        box = self._gather("qpos")[:, bq:bq + 7]
        ok = R.is_success(box[:, :3], box[:, 3:], self._goal_pos, self._goal_quat) & ~self._unstable
        return torch.as_tensor(ok, device=self.device)

    @property
    def summary_keys(self) -> tuple[str, ...]:
        """The per-episode keys of :meth:`run_episodes` that :meth:`episode_summary` gives."""
        keys = ("final_pos_error", "final_rot_error", "energy", "jerk")
        return keys + (("change_time", "change_factor") if self._change is not None else ())

    def episode_summary(self) -> dict[str, torch.Tensor]:
        """``{key: [N]}`` for :attr:`summary_keys`: :meth:`run_episodes`' per-episode values of the
        episode stepped so far (``step``, or ``run_episodes`` itself), with the same definitions and
        float64 inputs; at an episode's end the values :meth:`run_episodes` gives for its states. An
        env whose physics failed holds its last state, as in :meth:`run_episodes`."""
        held = np.arange(NUM_STEPS + 1)[None, :] > self._t[:, None]
        q = np.where(held[..., None], self._hist_q[np.arange(self.num_envs), self._t][:, None], self._hist_q)
        bq = self._idx.box_qpos
        box = self._gather("qpos")[:, bq:bq + 7]
        f = self._tensor
        out = {"final_pos_error": f(np.linalg.norm(box[:, :3] - self._goal_pos, axis=-1)),
               "final_rot_error": f(R.rotation_distance(box[:, 3:], self._goal_quat)),
               "energy": f(R.episode_energy(self._hist_tau, q)), "jerk": f(R.episode_jerk(q, self.dt))}
        if self._change is not None:
            out.update(change_time=f(self._change.step * CONTROL_DT), change_factor=f(self._change.value))
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        n = self.num_envs
        width = 2 * NUM_DOF if self.action_mode == "pd" else NUM_DOF
        action = self._as_array(tensordict.get("action"), f"action ({self.action_mode} mode)", (n, width))
        active = (self._t < NUM_STEPS) & ~self._unstable
        out = {
            "obs": np.empty((n, OBS_DIM)), "reward": np.zeros(n), "a": np.zeros((n, NUM_DOF)), "tau": np.zeros((n, NUM_DOF)),
            "tip": np.zeros((n, 3)), "rodz": np.zeros(n), "bad": np.zeros(n, dtype=bool),
        }
        envs = np.flatnonzero(active)
        if envs.size:
            self._step_batch(envs, action, out)
        for i in np.flatnonzero(~active):
            out["obs"][i] = self._observe(self._datas[i], i)
        self._fresh[envs] = False
        self._hist_tau[envs, self._t[envs]] = out["tau"][envs]
        self._t[envs] += 1
        self._hist_q[envs, self._t[envs]] = out["obs"][envs, :NUM_DOF]  # a failed step's: the state held
        self._leave_batch(envs[self._t[envs] >= NUM_STEPS])  # finished: the MjData hold the last state
        obs = out["obs"]
        is_last = self._t >= NUM_STEPS
        reward = R.compute_reward(
            self.reward_type, qpos=obs[:, :7], qvel=obs[:, 7:14], box_pos=obs[:, 14:17],
            box_quat=obs[:, 17:21], goal_pos=self._goal_pos, goal_quat=self._goal_quat,
            rod_tip_pos=obs[:, 28:31], rod_axis_z=out["rodz"], pd_torque=out["a"], is_last=is_last,
        )
        reward = np.where(active, reward, 0.0)
        reward = np.where(out["bad"], R.UNSTABLE_PENALTY, reward)
        self._unstable |= out["bad"]
        terminated = self._unstable.copy()
        truncated = is_last & ~terminated
        f = self._tensor
        return TensorDict(
            {
                "observation": f(obs),
                "context": f(self._context()),
                "init_pos": f(self._init_pos),
                "init_vel": f(self._init_vel),
                "reward": f(reward[:, None]),
                "done": f((terminated | truncated)[:, None], torch.bool),
                "terminated": f(terminated[:, None], torch.bool),
                "truncated": f(truncated[:, None], torch.bool),
            },
            batch_size=self.batch_size, device=self.device,
        )

    def _enter_batch(self, envs: np.ndarray) -> None:
        """Load the states of ``envs`` (in their ``MjData``) into the batch (:meth:`_track`, :meth:`_step`)."""
        b = self._episode_batch()
        b.reset(envs, stage=_STAGE_NONE)  # clears their warning counters
        b.set_models(self.model if self._change is None else self._models)
        for i in envs:
            d = self._datas[i]
            mujoco.mj_getState(self._models[i], d, b.state[i], _INTEGRATION_STATE)
            self._warn0[i] = d.warning.number[_BAD_WARNINGS]
        b.forward(envs, stage=_STAGE_VEL)
        self._in_batch[envs] = True

    def _leave_batch(self, envs: np.ndarray) -> None:
        """Copy the batch's states of ``envs`` back into their ``MjData`` (kinematics up to date)."""
        b = self._batch
        for i in envs[self._in_batch[envs]]:
            d, m = self._datas[i], self._models[i]
            mujoco.mj_setState(m, d, b.state[i], _INTEGRATION_STATE)
            d.warning.number[:] += b.warning[i, :, 1]
            mujoco.mj_forward(m, d)
        self._in_batch[envs] = False

    def _step_batch(self, envs: np.ndarray, action: np.ndarray, out: dict) -> None:
        """One control step of ``envs`` (all active): the torques of all of them at once in numpy,
        the substeps in the batch. An env's state stays in the batch until its episode ends
        (:meth:`_leave_batch`), fails, or it is reset; the readers take it from there (:meth:`_gather`).
        An env whose action is NaN or inf (in "pd" mode also huge, :data:`HUGE_VALUE`) is not stepped:
        it fails at this step, as a physics failure; finite torques are clipped or judged by the physics."""
        D = NUM_DOF
        act = action[envs]
        if self.action_mode == "pd":
            extreme = ~(np.abs(act) < HUGE_VALUE).all(axis=1)  # NaN fails the comparison
        else:
            extreme = ~np.isfinite(act).all(axis=1)
        act = np.where(extreme[:, None], 0.0, act)  # never applied: keeps NaN and inf out of the arithmetic
        enter = envs[~self._in_batch[envs]]
        if enter.size:
            self._enter_batch(enter)
        b, v = self._batch, self._batch_views
        if self._change is not None:
            t = self._t[envs]
            hit = self._change.step[envs] == t
            for tt in np.unique(t[hit]):
                self._on_control_step(int(tt), envs[hit & (t == tt)])
            if hit.any():
                b.set_models(self._models)  # the batch reads the edited models again
        qpos, qvel, bias = v["qpos"][envs], v["qvel"][envs], v["qfrc_bias"][envs, :D]
        if self.action_mode == "pd":
            a, tau = _pd_torque(act[:, :D], act[:, D:], qpos[:, :D], qvel[:, :D], bias)
        else:
            tau = np.clip(act, -TAU_MAX, TAU_MAX) if self.clip_torque else act
            # Effort is charged on the torque beyond gravity/Coriolis compensation, which is
            # the PD part a in "pd" mode (and fancy_gym's step-level action).
            a = tau - bias
        a[extreme], tau[extreme] = 0.0, 0.0
        out["a"][envs], out["tau"][envs] = a, tau
        v["ctrl"][envs] = tau
        raised = np.zeros(envs.size, dtype=bool)
        if not extreme.all():
            try:
                b.step(envs[~extreme], nstep=NUM_SUBSTEPS, stage=_STAGE_VEL)
            except SimulationError as err:  # MuJoCo raised in these envs; they kept their state
                raised = np.isin(envs, err.ids)
        new_q, new_v = v["qpos"][envs], v["qvel"][envs]
        s = new_q.sum(axis=1) + new_v.sum(axis=1)
        bad = raised | extreme | ~np.isfinite(s) | (np.abs(s) > HUGE_VALUE)
        bad |= ((b.warning[envs][:, _BAD_WARNINGS, 1] + self._warn0[envs]) > 0).any(axis=1)
        out["obs"][envs] = self._observations(new_q, new_v, v["site_xpos"][envs], envs)
        out["rodz"][envs] = v["xmat"][envs, self._idx.rod_body, 8]
        for k in np.flatnonzero(bad):  # back to the state before the step, held (unstable)
            i = int(envs[k])
            out["bad"][i] = True
            self._in_batch[i] = False
            self._restore(self._datas[i], i, qpos[k], qvel[k])
            out["obs"][i] = self._observe(self._datas[i], i)
            out["rodz"][i] = self._datas[i].xmat[self._idx.rod_body, 8]

    def close(self, *args, **kwargs):
        if self._pool is not None:
            self._pool.shutdown(wait=False)
            self._pool = None
        self._batch = None
        return super().close(*args, **kwargs)
