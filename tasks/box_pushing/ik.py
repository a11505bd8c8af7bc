"""Batched inverse kinematics of the Panda + rod from Franka's modified DH parameters.

The start posture of box pushing puts the rod tip at a point inside the box with the rod pointing
straight down.  :func:`solve_ik` solves that for a whole batch of targets at once with damped least
squares on the 6-D pose error, a null-space pull toward a rest posture, joint-limit clipping and
random restarts for the few targets that do not converge.

.. math::

    \\Delta q = J^\\top (J J^\\top + \\lambda^2 I)^{-1} e
              + (I - J^+ J)\\, k_0 (q_{rest} - q), \\qquad J^+ = J^\\top (J J^\\top + \\lambda^2 I)^{-1}

(damped least squares, Eq. (11) of [2]; null-space projection, Eq. (3.54) of [3]).

References:
    [1] Franka Control Interface documentation, "Denavit-Hartenberg parameters",
        https://frankaemika.github.io/docs/control_parameters.html
    [2] S. R. Buss, "Introduction to Inverse Kinematics with Jacobian Transpose, Pseudoinverse and
        Damped Least Squares methods", 2004.
    [3] B. Siciliano, L. Sciavicco, L. Villani, G. Oriolo, "Robotics: Modelling, Planning and
        Control", Springer 2009.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "DH_A", "DH_D", "DH_ALPHA", "Q_MIN", "Q_MAX", "QD_MAX", "QDD_MAX", "TAU_MAX", "BASE_POS", "ROD_LENGTH",
    "HAND_YAW", "Q_REST", "ROD_DOWN_ROT", "forward_kinematics", "solve_ik",
]

# Modified DH parameters of [1]: row i = joint i+1, then the flange (m, rad).
DH_A = np.array([0.0, 0.0, 0.0, 0.0825, -0.0825, 0.0, 0.088, 0.0])  # a_{i-1} (m)
DH_D = np.array([0.333, 0.0, 0.316, 0.0, 0.384, 0.0, 0.0, 0.107])  # d_i (m)
DH_ALPHA = np.array([0.0, -np.pi / 2, np.pi / 2, np.pi / 2, -np.pi / 2, np.pi / 2, np.pi / 2, 0.0])  # (rad)
# Joint position (rad), velocity (rad/s), acceleration (rad/s²) and torque (N m) limits [1].
Q_MIN = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
Q_MAX = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
QD_MAX = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
QDD_MAX = np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0])  # joint acceleration limits (rad/s²)
TAU_MAX = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])
BASE_POS = np.array([0.05, 0.0, 0.0])  # link0 in the world (m), as in panda_rod.xml
HAND_YAW = -np.pi / 4  # hand about the flange z axis (rad) [1]
ROD_LENGTH = 0.30  # flange to rod tip along the hand z axis (m)
# Rest posture for the null space: Franka's "ready" pose (flange pointing down) [1].
Q_REST = np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])
# Hand orientation with the rod pointing straight down and the hand x axis along world x:
# a rotation by pi about x, quaternion (w, x, y, z) = (0, 1, 0, 0).
ROD_DOWN_ROT = np.diag([1.0, -1.0, -1.0])


def _dh_transforms(q: np.ndarray) -> np.ndarray:
    """Frames of joints 1-7, the flange and the rod tip for joint positions ``q`` [B, 7] (rad).

    Returns:
        [B, 9, 4, 4] world transforms: joints 1-7 (z = joint axis), flange, rod tip (hand
        orientation).
    """
    batch = q.shape[0]
    theta = np.concatenate([q, np.zeros((batch, 1))], axis=1)  # flange has no joint
    ca, sa = np.cos(DH_ALPHA), np.sin(DH_ALPHA)
    ct, st = np.cos(theta), np.sin(theta)
    # Modified DH: T = RotX(alpha) TransX(a) RotZ(theta) TransZ(d), Craig (3.6).
    link = np.zeros((batch, 8, 4, 4))
    link[..., 0, 0] = ct
    link[..., 0, 1] = -st
    link[..., 0, 3] = DH_A
    link[..., 1, 0] = st * ca
    link[..., 1, 1] = ct * ca
    link[..., 1, 2] = -sa
    link[..., 1, 3] = -sa * DH_D
    link[..., 2, 0] = st * sa
    link[..., 2, 1] = ct * sa
    link[..., 2, 2] = ca
    link[..., 2, 3] = ca * DH_D
    link[..., 3, 3] = 1.0
    out = np.empty((batch, 9, 4, 4))
    current = np.broadcast_to(np.eye(4), (batch, 4, 4)).copy()
    current[:, :3, 3] = BASE_POS
    for i in range(8):
        current = current @ link[:, i]
        out[:, i] = current
    tip = np.eye(4)
    c, s = np.cos(HAND_YAW), np.sin(HAND_YAW)
    tip[:2, :2] = [[c, -s], [s, c]]
    tip[2, 3] = ROD_LENGTH
    out[:, 8] = current @ tip
    return out


def forward_kinematics(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rod tip position and hand orientation from the DH parameters.

    Args:
        q (np.ndarray): joint positions, shape [B, 7] (rad).

    Returns:
        ``(tip_pos [B, 3] (m), hand_rot [B, 3, 3])`` in the world frame.
    """
    frames = _dh_transforms(np.atleast_2d(np.asarray(q, dtype=np.float64)))
    return frames[:, 8, :3, 3], frames[:, 8, :3, :3]


def _pose_error(frames: np.ndarray, target_pos: np.ndarray, target_rot: np.ndarray, free_yaw: bool):
    tip = frames[:, 8, :3, 3]
    rot = frames[:, 8, :3, :3]
    e_pos = target_pos - tip
    if free_yaw:
        # Axis-only error: rotation taking the rod axis z onto the target's z, z x z_d.
        z, z_d = rot[:, :, 2], target_rot[:, :, 2]
        cos = np.clip(np.sum(z * z_d, axis=1), -1.0, 1.0)
        e_rot = np.cross(z, z_d)
        sin = np.linalg.norm(e_rot, axis=1)
        angle = np.arccos(cos)
        e_rot = e_rot * (angle / np.maximum(sin, 1e-12))[:, None]
        return e_pos, e_rot, angle
    # Orientation error 2 * sign(w) * vec(quat(R_d R^T)) (Eq. (3.91) of [3] in world coordinates).
    r = target_rot @ np.swapaxes(rot, 1, 2)
    w = 0.5 * np.sqrt(np.clip(1.0 + r[:, 0, 0] + r[:, 1, 1] + r[:, 2, 2], 0.0, None))
    vec = 0.5 * np.stack([r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0], r[:, 1, 0] - r[:, 0, 1]], axis=1)
    # vec = sin(theta) * axis and w = cos(theta / 2), so vec / w = 2 sin(theta / 2) * axis = 2 * quat
    # vector part.  Near 180 degrees (w -> 0) take the axis from the diagonal, R = 2 a a^T - I.
    e_rot = vec / np.maximum(w, 1e-3)[:, None]
    axis = np.sqrt(np.clip((np.diagonal(r, axis1=1, axis2=2) + 1.0) / 2.0, 0.0, None))
    e_rot = np.where((w < 1e-3)[:, None], 2.0 * axis, e_rot)
    angle = 2.0 * np.arccos(np.clip(w, 0.0, 1.0))
    return e_pos, e_rot, angle


def _jacobian(frames: np.ndarray) -> np.ndarray:
    """Geometric Jacobian [B, 6, 7] of the rod tip (linear; angular) in the world frame."""
    z = frames[:, :7, :3, 2]  # joint axes [B, 7, 3]
    o = frames[:, :7, :3, 3]  # joint origins [B, 7, 3]
    tip = frames[:, 8, None, :3, 3]
    jv = np.cross(z, tip - o)
    return np.concatenate([np.swapaxes(jv, 1, 2), np.swapaxes(z, 1, 2)], axis=1)


def solve_ik(
    target_pos: np.ndarray,
    target_rot: np.ndarray | None = None,
    *,
    q_init: np.ndarray | None = None,
    rng: np.random.Generator | None = None,
    max_iter: int = 150,
    num_restarts: int = 20,
    damping: float = 1e-2,
    null_gain: float = 0.2,
    pos_tol: float = 1e-4,
    rot_tol: float = 1e-3,
    margin: float = 0.02,
    free_yaw: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Joint positions that put the rod tip at ``target_pos`` with hand orientation ``target_rot``.

    Args:
        target_pos (np.ndarray): rod-tip targets, shape [B, 3] (m, world frame).
        target_rot (np.ndarray, optional): hand orientations [B, 3, 3] or [3, 3]; default rod
            pointing down (:data:`ROD_DOWN_ROT`).
        q_init (np.ndarray, optional): first guess [B, 7] or [7] (rad); default :data:`Q_REST`
            turned toward the target.
        rng (np.random.Generator, optional): source of the restart guesses (default seed 0).
        max_iter (int): DLS iterations per attempt.
        num_restarts (int): attempts from random joint positions for unconverged targets.
        damping (float): DLS damping lambda.
        null_gain (float): gain of the null-space pull toward the rest posture.
        pos_tol (float): position tolerance (m).
        rot_tol (float): orientation tolerance (rad).
        margin (float): solutions stay this far inside the joint limits (rad).
        free_yaw (bool): constrain only the rod axis (5-D task; the rotation about the symmetric
            rod is left to the null space) instead of the full hand orientation.

    Returns:
        ``(q [B, 7] (rad), success [B] bool)``; for failures ``q`` is the best attempt.

    Examples:
        >>> q, ok = solve_ik(np.array([[0.4, 0.3, 0.05]]))
        >>> bool(ok[0])
        True
    """
    target_pos = np.atleast_2d(np.asarray(target_pos, dtype=np.float64))
    if target_pos.ndim != 2 or target_pos.shape[1] != 3:
        raise ValueError(f"target_pos must have shape [B, 3], got {target_pos.shape}")
    batch = target_pos.shape[0]
    if target_rot is None:
        target_rot = ROD_DOWN_ROT
    target_rot = np.broadcast_to(np.asarray(target_rot, dtype=np.float64), (batch, 3, 3))
    rng = np.random.default_rng(0) if rng is None else rng
    lo, hi = Q_MIN + margin, Q_MAX - margin
    if q_init is None:
        q_init = np.broadcast_to(Q_REST, (batch, 7)).copy()
        rel = target_pos - BASE_POS
        q_init[:, 0] = np.arctan2(rel[:, 1], rel[:, 0])
        q_init[:, 6] = Q_REST[6] + q_init[:, 0]  # keep the hand's yaw in the world
    q_best = np.broadcast_to(np.clip(q_init, lo, hi), (batch, 7)).copy()
    q_rest = q_best.copy()  # null-space target: the first guess
    err_best = np.full(batch, np.inf)
    success = np.zeros(batch, dtype=bool)
    todo = np.arange(batch)
    for attempt in range(num_restarts + 1):
        if attempt == 0:
            q = q_best[todo].copy()
        else:
            q = rng.uniform(lo, hi, size=(todo.size, 7))
        q, err, ok = _dls(q, target_pos[todo], target_rot[todo], lo, hi, max_iter, damping, null_gain,
                          pos_tol, rot_tol, q_rest[todo], free_yaw)
        better = (err < err_best[todo]) | ok  # a converged attempt always wins
        q_best[todo[better]] = q[better]
        err_best[todo[better]] = err[better]
        success[todo[ok]] = True
        todo = todo[~ok]
        if todo.size == 0:
            break
    return q_best, success


def _dls(q, target_pos, target_rot, lo, hi, max_iter, damping, null_gain, pos_tol, rot_tol, q_rest,
         free_yaw):
    """Damped least squares from ``q`` [B, 7]; returns (q, error score, converged)."""
    rows = 5 if free_yaw else 6
    eye_task = np.eye(rows)
    eye7 = np.eye(7)
    polish = (2 * max_iter) // 3  # last third: no null-space pull, so the damped step converges
    for it in range(max_iter):
        frames = _dh_transforms(q)
        e_pos, e_rot, angle = _pose_error(frames, target_pos, target_rot, free_yaw)
        done = (np.linalg.norm(e_pos, axis=1) < pos_tol) & (angle < rot_tol)
        if done.all():
            break
        jac = _jacobian(frames)  # [B, 6, 7]
        e_rot = _clip_norm(e_rot, 0.5)
        if free_yaw:
            # Only the rod axis is constrained: keep the angular rows about the hand's x and y axes.
            hand_xy = frames[:, 8, :3, :2]  # [B, 3, 2]
            jac = np.concatenate([jac[:, :3], np.swapaxes(hand_xy, 1, 2) @ jac[:, 3:]], axis=1)
            e_rot = (np.swapaxes(hand_xy, 1, 2) @ e_rot[..., None])[..., 0]
        e = np.concatenate([_clip_norm(e_pos, 0.1), e_rot], axis=1)
        jjt = jac @ np.swapaxes(jac, 1, 2) + damping**2 * eye_task
        jpinv = np.swapaxes(jac, 1, 2) @ np.linalg.inv(jjt)  # [B, 7, rows]
        dq = (jpinv @ e[..., None])[..., 0]
        null = eye7 - jpinv @ jac
        if it < polish:
            dq += (null @ (null_gain * (q_rest - q))[..., None])[..., 0]
        q = np.where(done[:, None], q, np.clip(q + dq, lo, hi))
    frames = _dh_transforms(q)
    e_pos, _, angle = _pose_error(frames, target_pos, target_rot, free_yaw)
    pos_err = np.linalg.norm(e_pos, axis=1)
    ok = (pos_err < pos_tol) & (angle < rot_tol)
    return q, pos_err + 0.1 * angle, ok


def _clip_norm(x: np.ndarray, max_norm: float) -> np.ndarray:
    norm = np.linalg.norm(x, axis=1, keepdims=True)
    return x * np.minimum(1.0, max_norm / np.maximum(norm, 1e-12))
