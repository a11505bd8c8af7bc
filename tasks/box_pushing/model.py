"""MuJoCo model of the box-pushing scene: loading, indices, constants and render geometry."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from tasks.box_pushing.ik import Q_MAX, Q_MIN, QD_MAX, QDD_MAX, TAU_MAX
from tasks.geoms import render_geoms as geoms_of

__all__ = [
    "SCENE_PATH", "ROBOT_PATH", "NUM_DOF", "NUM_SUBSTEPS", "NUM_STEPS", "TIMESTEP", "CONTROL_DT",
    "KP", "KD", "PD_TORQUE_LIMIT", "BOX_REGION", "BOX_REST_Z", "TIP_HEIGHT", "MIN_GOAL_DISTANCE",
    "FIXED_START", "SceneIndex", "load_model", "render_geoms", "Q_MIN", "Q_MAX", "QD_MAX", "QDD_MAX", "TAU_MAX",
]

ASSETS = Path(__file__).resolve().parent.parent / "assets"
SCENE_PATH = ASSETS / "box_pushing_scene.xml"
ROBOT_PATH = ASSETS / "panda_rod.xml"

NUM_DOF = 7
TIMESTEP = 0.002  # physics step (s), as in the scene file
NUM_SUBSTEPS = 10  # physics steps per control step
CONTROL_DT = TIMESTEP * NUM_SUBSTEPS  # 0.02 s
NUM_STEPS = 100  # control steps per episode (2 s)
# PD gains on joint position (N m / rad) and velocity (N m s / rad): fancy_gym's box pushing uses
# p_gains = 0.01 * [120, 120, 120, 120, 50, 30, 10], d_gains = 0.01 * [10, 10, 10, 10, 6, 5, 3]
# (fancy_gym/envs/__init__.py) and then scales the [-1, 1]-clipped controller output by 10 N m
# (box_pushing_env.py), i.e. these gains with a +-10 N m clip.
KP = np.array([12.0, 12.0, 12.0, 12.0, 5.0, 3.0, 1.0])
KD = np.array([1.0, 1.0, 1.0, 1.0, 0.6, 0.5, 0.3])
PD_TORQUE_LIMIT = 10.0  # N m
# Box start (random start) and goal region: x, y (m) and yaw (rad).
BOX_REGION = np.array([[0.3, -0.45, 0.0], [0.6, 0.45, 2 * np.pi]])
FIXED_START = np.array([0.4, 0.3, 0.0])  # x (m), y (m), yaw (rad)
MIN_GOAL_DISTANCE = 0.3  # goal at least this far from the start box (m)
BOX_REST_Z = 0.01  # box body origin (centre of the base plate) resting on the table (m)
TIP_HEIGHT = 0.05  # rod tip height at the start: 3 cm above the base plate's top at 0.02 m (m)


@dataclass(frozen=True)
class SceneIndex:
    """Addresses in a compiled scene (all ``int``)."""

    box_body: int
    goal_body: int
    goal_mocap: int
    rod_body: int
    rod_tip_site: int
    box_qpos: int  # start of the box free joint in qpos (7 values: pos, quat w x y z)
    box_qvel: int  # start of the box free joint in qvel (6 values)

    @classmethod
    def of(cls, model: mujoco.MjModel) -> "SceneIndex":
        box = model.body("box").id
        goal = model.body("goal").id
        joint = model.joint("box_joint").id
        return cls(
            box_body=box,
            goal_body=goal,
            goal_mocap=int(model.body_mocapid[goal]),
            rod_body=model.body("rod").id,
            rod_tip_site=model.site("rod_tip").id,
            box_qpos=int(model.jnt_qposadr[joint]),
            box_qvel=int(model.jnt_dofadr[joint]),
        )


def load_model() -> mujoco.MjModel:
    """Compile the scene; MuJoCo's auto-reset on bad accelerations is disabled (the env handles it)."""
    model = mujoco.MjModel.from_xml_path(str(SCENE_PATH))
    if abs(model.opt.timestep - TIMESTEP) > 1e-12:
        raise RuntimeError(f"{SCENE_PATH} has timestep {model.opt.timestep}, expected {TIMESTEP}")
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_AUTORESET)
    return model


def render_geoms(model: mujoco.MjModel) -> list[dict]:
    """Drawable geoms (:func:`tasks.geoms.render_geoms`): the visual geoms of the robot and goal, the
    box and the table (not the robot's collision geoms, which double its visual ones)."""
    box = model.body("box").id

    def keep(g: int) -> bool:
        visual = model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0
        return bool(visual or int(model.geom_bodyid[g]) == box or model.geom(g).name == "table")

    return geoms_of(model, keep)
