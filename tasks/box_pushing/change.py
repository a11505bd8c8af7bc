"""A change of the box's physics at a random moment of the episode (``BoxPushingEnv(change=...)``):
the variant in which a plan made at the start goes stale, so replanning from the measured state matters.

At a control step drawn uniformly from ``change_steps`` per episode, the box–table sliding friction
(``change="friction"``: the sliding coefficient of the table and of the box's base plate; MuJoCo
takes the larger of a contact's two) or the box's mass and inertia (``change="mass"``) is multiplied
by a factor drawn log-uniformly from ``change_factor``. Nothing in the context or the observation
says so; a re-planning policy sees the box move differently. Each env holds its own ``MjModel``
copy so the change stays in its episode; a reset restores the scene's values. After a mass change
MuJoCo's derived constants are recomputed (``mj_setConst``, on a scratch ``MjData``), so the box is
what a model compiled with that mass would simulate.
"""

from __future__ import annotations

import copy

import mujoco
import numpy as np

__all__ = ["PhysicsChange", "CHANGES"]

CHANGES = ("none", "friction", "mass")


class PhysicsChange:
    """Per-env model copies, the drawn change steps and factors, and their application.

    Args:
        model: the scene's model (copied ``num_envs`` times).
        num_envs: envs of the task.
        box_body: the box's body id.
        kind, steps, factor: ``change``, ``change_steps`` and ``change_factor`` of the task.
        num_steps: control steps per episode.
    """

    def __init__(self, model: mujoco.MjModel, num_envs: int, box_body: int, kind: str, steps, factor, num_steps: int):
        if kind not in CHANGES[1:]:
            raise ValueError(f"change must be one of {list(CHANGES)}, got {kind!r}")
        try:
            steps = tuple(int(v) for v in steps)
            factor = tuple(float(v) for v in factor)
        except (TypeError, ValueError):
            raise ValueError(f"change_steps and change_factor must be pairs of numbers, got {steps!r}, {factor!r}") from None
        if len(steps) != 2 or not 0 <= steps[0] <= steps[1] < num_steps:
            raise ValueError(f"change_steps must be (first, last) with 0 <= first <= last < {num_steps}, got {steps!r}")
        if len(factor) != 2 or not 0 < factor[0] <= factor[1] < float("inf"):
            raise ValueError(f"change_factor must be (low, high) with 0 < low <= high, got {factor!r}")
        self.kind, self.steps, self.factor, self.box_body = kind, steps, factor, box_body
        self.models = [copy.deepcopy(model) for _ in range(num_envs)]
        self.geoms = np.array([model.geom("table").id, model.geom("box_base").id])
        self.base = {name: getattr(model, name).copy() for name in ("geom_friction", "body_mass", "body_inertia")}
        self.step = np.full(num_envs, -1, dtype=np.int64)  # each env's change step
        self.value = np.ones(num_envs)  # each env's factor

    def restore(self, i: int) -> None:
        """Env ``i``'s model back to the scene's values."""
        m = self.models[i]
        for name, value in self.base.items():
            getattr(m, name)[:] = value
        if self.kind == "mass":
            mujoco.mj_setConst(m, mujoco.MjData(m))

    def draw(self, rng: np.random.Generator, envs: np.ndarray, total: int, rows: slice | None) -> None:
        """Draw the change steps and factors of ``total`` episodes (a shard's whole batch) and keep
        ``rows`` of them (None: all) for ``envs``."""
        first, last = self.steps
        steps = rng.integers(first, last + 1, size=total)
        lo, hi = np.log(self.factor)
        values = np.exp(rng.uniform(lo, hi, size=total))
        if rows is not None:
            steps, values = steps[rows], values[rows]
        self.step[envs], self.value[envs] = steps, values

    def apply(self, t: int, envs: np.ndarray) -> None:
        """Change the models of those ``envs`` whose change step is ``t``."""
        for i in envs[self.step[envs] == t]:
            m, f = self.models[i], self.value[i]
            if self.kind == "friction":
                m.geom_friction[self.geoms, 0] = self.base["geom_friction"][self.geoms, 0] * f
            else:
                b = self.box_body
                m.body_mass[b] = self.base["body_mass"][b] * f
                m.body_inertia[b] = self.base["body_inertia"][b] * f
                mujoco.mj_setConst(m, mujoco.MjData(m))
