"""Drawable geoms of a MuJoCo model, as tasks declare them to the loggers (``HasBodies.render_geoms``).

A geom is drawn in its body's frame, so a logger that has the bodies' poses per state
(``body_pos``, ``body_quat``) moves it with its body. Only primitive shapes are given; a plane or a
mesh is left out (the loggers draw primitives).
"""

from __future__ import annotations

from typing import Callable

import mujoco

__all__ = ["GEOM_TYPES", "render_geoms"]

#: MuJoCo geom type -> (the loggers' name for it, the number of ``geom_size`` entries it uses)
GEOM_TYPES = {
    int(mujoco.mjtGeom.mjGEOM_BOX): ("box", 3),
    int(mujoco.mjtGeom.mjGEOM_CAPSULE): ("capsule", 2),
    int(mujoco.mjtGeom.mjGEOM_CYLINDER): ("cylinder", 2),
    int(mujoco.mjtGeom.mjGEOM_SPHERE): ("sphere", 1),
}


def render_geoms(model: mujoco.MjModel, keep: Callable[[int], bool] = lambda geom: True) -> list[dict]:
    """The primitive geoms of ``model`` for which ``keep(geom id)`` holds.

    Returns:
        list of ``{"name", "body", "type", "size", "pos", "quat", "rgba"}``; ``size`` in MuJoCo's
        convention (m: box half-extents, capsule/cylinder radius and half-length, sphere radius),
        ``pos``/``quat`` (w, x, y, z) in the body frame, ``body`` the body's name.
    """
    out = []
    for g in range(model.ngeom):
        kind = GEOM_TYPES.get(int(model.geom_type[g]))
        if kind is None or not keep(g):
            continue
        name, num = kind
        out.append({
            "name": model.geom(g).name,
            "body": model.body(int(model.geom_bodyid[g])).name,
            "type": name,
            "size": [float(s) for s in model.geom_size[g, :num]],
            "pos": [float(p) for p in model.geom_pos[g]],
            "quat": [float(q) for q in model.geom_quat[g]],
            "rgba": [float(c) for c in model.geom_rgba[g]],
        })
    return out
