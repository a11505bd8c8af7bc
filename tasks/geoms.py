"""Drawable geoms of a MuJoCo model, as tasks declare them to the loggers (``HasBodies.render_geoms``).

A geom is drawn in its body's frame, so a logger that has the bodies' poses per state
(``body_pos``, ``body_quat``) moves it with its body. Primitive shapes are given by their sizes; a
mesh (on request) by its vertices and triangles, coarsened by vertex clustering so that a logged
episode stays small; a plane or a height field is left out.
"""

from __future__ import annotations

from typing import Callable

import mujoco
import numpy as np

__all__ = ["GEOM_TYPES", "body_label", "cluster_vertices", "drawable_geoms", "geom_rgba", "render_geoms",
           "visible_in_viewer"]

#: MuJoCo geom type -> (the loggers' name for it, the number of ``geom_size`` entries it uses)
GEOM_TYPES = {
    int(mujoco.mjtGeom.mjGEOM_BOX): ("box", 3),
    int(mujoco.mjtGeom.mjGEOM_CAPSULE): ("capsule", 2),
    int(mujoco.mjtGeom.mjGEOM_CYLINDER): ("cylinder", 2),
    int(mujoco.mjtGeom.mjGEOM_SPHERE): ("sphere", 1),
    int(mujoco.mjtGeom.mjGEOM_ELLIPSOID): ("ellipsoid", 3),
    int(mujoco.mjtGeom.mjGEOM_MESH): ("mesh", 0),
}
#: the geom groups MuJoCo's visualiser shows by default (``mjvOption.geomgroup``: groups 0, 1 and 2)
VIEWER_GROUPS = (0, 1, 2)
_DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0], dtype=np.float32)


def body_label(model: mujoco.MjModel, b: int) -> str:
    """Body ``b``'s name, or ``body_<id>`` for an unnamed one (Meta-World's assets have several, and
    the loggers key a body's frame by its name)."""
    return model.body(b).name or f"body_{b}"


def geom_rgba(model: mujoco.MjModel, g: int) -> np.ndarray:
    """The colour MuJoCo's visualiser draws geom ``g`` in: its material's where the geom keeps the
    default rgba (0.5, 0.5, 0.5, 1) and has a material, else its own (``mjv_updateScene``'s rule)."""
    rgba = model.geom_rgba[g]
    mat = int(model.geom_matid[g])
    if mat >= 0 and np.array_equal(rgba, _DEFAULT_RGBA):
        return model.mat_rgba[mat].copy()
    return rgba.copy()


def visible_in_viewer(model: mujoco.MjModel) -> Callable[[int], bool]:
    """``keep`` for :func:`render_geoms`: the geoms MuJoCo's visualiser draws by default, those of
    :data:`VIEWER_GROUPS` with a colour that is not fully transparent (collision-only geoms of
    Meta-World's assets sit in group 4 or have alpha 0)."""
    return lambda g: int(model.geom_group[g]) in VIEWER_GROUPS and float(geom_rgba(model, g)[3]) > 0.0


def cluster_vertices(vertices: np.ndarray, faces: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """A coarser triangle mesh: vertex clustering (Rossignac & Borrel 1993).

    The vertices are binned on a grid of ``cell`` (m); each occupied cell's vertices merge into their
    mean, and the triangles whose corners fall into fewer than three cells, or repeat another, are
    dropped. Written here because none of erl's dependencies decimates meshes.

    Returns:
        ``(vertices [V', 3], faces [F', 3])``, the faces indexing the new vertices.
    """
    if not cell > 0:
        raise ValueError(f"cell must be a positive length in m, got {cell!r}")
    keys = np.floor(vertices / cell).astype(np.int64)
    _, cluster, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    cluster = cluster.reshape(-1)
    merged = np.zeros((counts.size, 3))
    np.add.at(merged, cluster, vertices)
    merged /= counts[:, None]
    tri = cluster[faces]
    proper = (tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])
    tri = tri[proper]
    _, first = np.unique(np.sort(tri, axis=1), axis=0, return_index=True)
    tri = tri[np.sort(first)]
    used = np.unique(tri)  # clusters left without a triangle are dropped, the rest renumbered
    renumber = np.full(counts.size, -1, dtype=np.int64)
    renumber[used] = np.arange(used.size)
    return merged[used], renumber[tri]


def drawable_geoms(model: mujoco.MjModel, keep: Callable[[int], bool] = lambda geom: True,
                   meshes: bool = False) -> list[int]:
    """The ids of the geoms :func:`render_geoms` gives: of a type the loggers draw (meshes only where
    ``meshes``) and for which ``keep`` holds."""
    return [g for g in range(model.ngeom)
            if (kind := GEOM_TYPES.get(int(model.geom_type[g]))) is not None and (meshes or kind[0] != "mesh") and keep(g)]


def _mesh(model: mujoco.MjModel, g: int, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Geom ``g``'s mesh in the geom's frame: vertices ``[V, 3]`` (m) and triangles ``[F, 3]``."""
    m = int(model.geom_dataid[g])
    va, vn = int(model.mesh_vertadr[m]), int(model.mesh_vertnum[m])
    fa, fn = int(model.mesh_faceadr[m]), int(model.mesh_facenum[m])
    vertices = model.mesh_vert[va:va + vn].astype(np.float64)
    faces = model.mesh_face[fa:fa + fn].astype(np.int64)  # indices into this mesh's vertices
    return (vertices, faces) if cell == 0 else cluster_vertices(vertices, faces, cell)


def render_geoms(model: mujoco.MjModel, keep: Callable[[int], bool] = lambda geom: True,
                 mesh_cell: float | None = None) -> list[dict]:
    """The drawable geoms of ``model`` for which ``keep(geom id)`` holds.

    Args:
        model: the compiled model.
        keep: which geoms (by id) to give.
        mesh_cell: meshes too, coarsened with :func:`cluster_vertices` on cells of this size (m;
            0: the full meshes); None leaves meshes out.

    Returns:
        list of ``{"name", "body", "type", "size", "pos", "quat", "rgba"}``; ``size`` in MuJoCo's
        convention (m: box and ellipsoid half-extents, capsule/cylinder radius and half-length, sphere
        radius; none for a mesh), ``pos``/``quat`` (w, x, y, z) in the body frame, ``body`` the body's
        :func:`body_label`, ``rgba`` as the visualiser draws it (:func:`geom_rgba`). A mesh also has ``vertices``
        ``[[x, y, z], ...]`` (m, in the geom's frame) and ``faces`` ``[[i, j, k], ...]``.
    """
    if mesh_cell is not None and not mesh_cell >= 0:
        raise ValueError(f"mesh_cell must be None or a length >= 0 in m, got {mesh_cell!r}")
    out = []
    for g in drawable_geoms(model, keep, meshes=mesh_cell is not None):
        name, num = GEOM_TYPES[int(model.geom_type[g])]
        geom = {
            "name": model.geom(g).name,
            "body": body_label(model, int(model.geom_bodyid[g])),
            "type": name,
            "size": [float(s) for s in model.geom_size[g, :num]],
            "pos": [float(p) for p in model.geom_pos[g]],
            "quat": [float(q) for q in model.geom_quat[g]],
            "rgba": [float(c) for c in geom_rgba(model, g)],
        }
        if name == "mesh":
            vertices, faces = _mesh(model, g, float(mesh_cell))
            geom["vertices"], geom["faces"] = vertices.tolist(), faces.tolist()
        out.append(geom)
    return out
