"""The episode record: what the rollout loggers write, converted from a task's episode TensorDict.

A task's ``run_episodes`` returns a TensorDict ``[N]`` (see ``docs/interfaces.md``). The loggers keep a few
of its ``N`` episodes and every leaf of them, classified by its time axis:

* ``"state"`` keys have ``T + 1`` entries along dim 1 (index 0 = after reset, time ``s * dt``):
  ``pos``, ``vel``, ``observation``, ``body_pos``, ``body_quat`` and a task's own (a box's pose, ...).
* ``"control"`` keys have ``T`` entries (control step ``t`` at time ``(t + 1) * dt``): ``pos_des``,
  ``vel_des``, ``action``, ``reward``, ``done`` and the MP statistics ``pos_std``, ``vel_std``,
  ``pos_mean``, ``vel_mean`` that the logger accepts next to the episodes.
* ``"episode"`` keys are everything else (``success``, ``episode_return``, ``context``, a task's goal pose, ...);
  undocumented ones with more than ``MAX_EXTRA_ELEMENTS`` (256) entries per episode are not logged (a training
  batch's ``weight_scale_tril`` ``[N, P, P]``), small ones are (``init_pos``, ``weight_mean``, log-probs).

Keys not listed above are classified by their dim 1 (``T + 1`` → state, ``T`` → control, else episode);
nested keys are flattened with ``"."``. :class:`EpisodeRecord` holds the selected episodes as NumPy arrays
so that both loggers convert each tensor once; :class:`Scene` holds what to draw: the geometry
(``env.body_names``, ``env.render_geoms()``) and the task's ``render_spec``, which names the episode keys
that are moving frames, targets and paths. Nothing here knows a task: a new one logs its episodes by
declaring them (see :data:`RENDER_SECTIONS`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

__all__ = [
    "CONTROL_KEYS",
    "EpisodeRecord",
    "MP_KEYS",
    "STATE_KEYS",
    "Scene",
    "dumps",
    "json_float",
    "json_floats",
    "make_record",
]

STATE_KEYS = ("pos", "vel", "observation", "body_pos", "body_quat")
CONTROL_KEYS = ("pos_des", "vel_des", "action", "reward", "done", "pos_std", "vel_std", "pos_mean", "vel_mean")
MP_KEYS = ("pos_std", "vel_std", "pos_mean", "vel_mean")
REQUIRED_KEYS = ("pos", "vel", "pos_des", "vel_des", "reward")
#: per-episode keys of docs/interfaces.md, always logged
EPISODE_KEYS = ("episode_return", "success", "unstable", "context", "final_pos_error", "final_rot_error", "energy",
                "jerk")
#: other per-episode keys (e.g. the policy's ``weight_mean`` in a training batch) are logged up to this size
MAX_EXTRA_ELEMENTS = 256
GEOM_TYPES = ("box", "capsule", "cylinder", "sphere", "ellipsoid", "mesh")
#: the number of MuJoCo size entries each geom type uses (a mesh is given by its vertices and faces)
GEOM_SIZES = {"box": 3, "ellipsoid": 3, "capsule": 2, "cylinder": 2, "sphere": 1, "mesh": 0}

_DTYPES = {
    "float32": torch.float32,
    "float64": torch.float64,
    "float16": torch.float16,
    "bfloat16": torch.bfloat16,
    "int64": torch.int64,
    "int32": torch.int32,
    "int16": torch.int16,
    "int8": torch.int8,
    "uint8": torch.uint8,
    "bool": torch.bool,
}


def dtype_name(dtype: torch.dtype) -> str:
    """``torch.float32`` -> ``"float32"`` (the name stored in the MCAP layout)."""
    return str(dtype).removeprefix("torch.")


def dtype_from_name(name: str) -> torch.dtype:
    """Inverse of :func:`dtype_name`; raises ``ValueError`` for an unknown name."""
    if name not in _DTYPES:
        raise ValueError(f"unknown dtype {name!r}; expected one of {sorted(_DTYPES)}")
    return _DTYPES[name]


_POS_INF = "__erl_+inf__"
_NEG_INF = "__erl_-inf__"


#: 10**n for n = 0..22, exact as doubles (5**22 < 2**53)
_POW10 = np.array([float(10**n) for n in range(23)])


def _short_doubles(array: np.ndarray) -> np.ndarray:
    """A float32 (float16) ``array`` as doubles of few decimal digits: each value rounded to the
    fewest significant digits (1 to 9) whose nearest double casts back to the same value, so that
    its ``repr`` is that short decimal; the exact double where none is found (beyond 1e-14..1e21).

    numpy finds the shortest decimals too (``astype(str)``), but formats value by value, about 1 µs
    each; this is vectorised. The division ``r / 10**n`` of exact integers is correctly rounded,
    hence the double nearest to the decimal ``r·10^-n``; every pick is checked by the cast back."""
    x = array.astype(np.float64)
    out = x.copy()
    nonzero = np.isfinite(x) & (x != 0)
    e = np.zeros(x.shape, dtype=np.int64)
    e[nonzero] = np.floor(np.log10(np.abs(x[nonzero])))
    todo = nonzero & (e >= -14) & (e <= 21)  # where every 10**n used is exact
    # a float32 whose shortest decimal has j <= 6 digits is within 2**-24 (relative) of it, far inside
    # half a unit of the 6th digit (>= 5e-7 relative): rounding to 6 digits finds that decimal, and the
    # search starts there; a float16 (2**-11) needs every count from 1
    for k in range(6 if array.dtype == np.float32 else 1, 10):
        if not todo.any():
            break
        n = np.where(todo, k - 1 - e, 0)
        p = _POW10[np.minimum(np.abs(n), 22)]
        y = np.where(n >= 0, np.round(x * p) / p, np.round(x / p) * p)
        with np.errstate(over="ignore"):  # a rounding up past the dtype's largest value: inf, not a match
            ok = todo & (y.astype(array.dtype) == array)
        out[ok] = y[ok]
        todo &= ~ok
    return out


def json_floats(array: np.ndarray) -> Any:
    """Nested Python lists of ``array`` that :func:`dumps` encodes exactly and as standard JSON.

    Floats go through ``float()`` (``tolist``), whose shortest ``repr`` parses back to the same double.
    A float32 (float16) array goes first through its shortest decimals (:func:`_short_doubles`):
    JSON text about half as long as the float32's exact double (``0.6`` rather than
    ``0.6000000238418579``), which :func:`from_json_floats`'s cast to the recorded dtype reads back
    exactly. JSON has no NaN/Inf: NaN is written as ``null`` and ±Inf
    as ``±1e999`` (which ``json.loads`` and JavaScript's ``JSON.parse`` read back as ±Infinity).
    """
    array = np.asarray(array)
    if array.dtype in (np.float32, np.float16):
        array = _short_doubles(array)
    if array.dtype.kind != "f" or np.isfinite(array).all():
        return array.tolist()
    obj = np.array(array.astype(np.float64), dtype=object)
    obj[np.isnan(array)] = None
    obj[np.isposinf(array)] = _POS_INF
    obj[np.isneginf(array)] = _NEG_INF
    return obj.tolist()


def json_float(value: float) -> Any:
    """One float as :func:`json_floats` encodes it."""
    value = float(value)
    if math.isfinite(value):
        return value
    return None if math.isnan(value) else (_POS_INF if value > 0 else _NEG_INF)


_ENCODER = json.JSONEncoder(allow_nan=False, separators=(",", ":"))


def dumps(obj: Any) -> bytes:
    """Compact standard JSON (UTF-8) of ``obj`` built with :func:`json_floats` / :func:`json_float`."""
    text = _ENCODER.encode(obj)
    if "__erl_" in text:
        text = text.replace(f'"{_POS_INF}"', "1e999").replace(f'"{_NEG_INF}"', "-1e999")
    return text.encode()


def from_json_floats(value: Any, dtype: torch.dtype, shape: Sequence[int]) -> torch.Tensor:
    """Tensor of ``dtype`` and ``shape`` from :func:`json_floats` output (``None`` -> NaN)."""
    if dtype.is_floating_point:
        array = np.array(value, dtype=np.float64)  # None (a NaN written as null) becomes NaN
    elif dtype == torch.bool:
        array = np.array(value, dtype=bool)
    else:
        array = np.array(value, dtype=np.int64)
    return torch.from_numpy(array.reshape(tuple(shape))).to(dtype)


#: sections of a task's ``render_spec`` (plain data, so that tasks import nothing from erl):
#:
#: * ``frames``: ``{name: {"position": state key [T+1, 3], "orientation": state key [T+1, 4] (w, x, y, z) or None}}``,
#:   a moving frame (drawn unless ``name`` is a body; geoms of body ``name`` follow it);
#: * ``targets``: ``{name: {"position": episode key [3], "orientation": episode key [4] or None,
#:   "marker": [hx, hy, hz] or None}}``, a fixed frame per episode with a wireframe box marker;
#: * ``paths``: ``{name: state key [T+1, 3]}``, a point's path over the episode and the point moving along it;
#: * ``points``: ``{name: episode key [K, 3]}``, fixed points of an episode (e.g. via-points).
RENDER_SECTIONS = ("frames", "targets", "paths", "points")


def check_render_spec(spec: Mapping | None) -> dict:
    """A ``render_spec`` in its normal form (every section present); raises ``ValueError`` naming a bad entry."""
    spec = dict(spec or {})
    unknown = sorted(set(spec) - set(RENDER_SECTIONS))
    if unknown:
        raise ValueError(f"render_spec has sections {unknown}; allowed: {list(RENDER_SECTIONS)}")
    out = {}
    for section in RENDER_SECTIONS:
        entries = dict(spec.get(section) or {})
        norm = {}
        for name, entry in entries.items():
            if section in ("paths", "points"):
                if not isinstance(entry, str):
                    raise ValueError(f"render_spec[{section!r}][{name!r}] must be a key name, got {entry!r}")
                norm[str(name)] = entry
                continue
            if not isinstance(entry, Mapping) or not isinstance(entry.get("position"), str):
                raise ValueError(f"render_spec[{section!r}][{name!r}] must be a dict with a 'position' key name, "
                                 f"got {entry!r}")
            allowed = {"position", "orientation"} | ({"marker"} if section == "targets" else set())
            extra = sorted(set(entry) - allowed)
            if extra:
                raise ValueError(f"render_spec[{section!r}][{name!r}] has {extra}; allowed: {sorted(allowed)}")
            item = {"position": entry["position"], "orientation": entry.get("orientation")}
            if section == "targets":
                marker = entry.get("marker")
                item["marker"] = None if marker is None else [float(v) for v in marker]
                if item["marker"] is not None and len(item["marker"]) != 3:
                    raise ValueError(f"render_spec['targets'][{name!r}]['marker'] must be 3 half sizes, got {marker!r}")
            norm[str(name)] = item
        out[section] = norm
    return out


@dataclass
class Scene:
    """What a logger draws: the task's ``body_names``, ``render_geoms()`` and ``render_spec``.

    Args:
        body_names (list[str]): ``B`` names matching dim 2 of ``body_pos`` / ``body_quat``.
        geoms (list[dict]): ``{"name", "body", "type", "size", "pos", "quat" (w, x, y, z), "rgba"}`` in the body
            frame, MuJoCo size convention (m); a ``"mesh"`` has ``vertices`` ``[V, 3]`` (m, in the geom's frame)
            and ``faces`` ``[F, 3]`` instead of sizes. Missing ``pos``/``quat``/``rgba`` get defaults.
        render (dict): the task's ``render_spec`` (see :data:`RENDER_SECTIONS`), normalised.
    """

    body_names: list[str] = field(default_factory=list)
    geoms: list[dict] = field(default_factory=list)
    render: dict = field(default_factory=lambda: check_render_spec(None))

    @classmethod
    def build(cls, body_names: Iterable[str] | None, geoms: Iterable[Mapping] | None,
              render: Mapping | None = None) -> "Scene":
        """Validate and normalise; raises ``ValueError`` naming the first bad geom or render entry."""
        names = [str(n) for n in (body_names or [])]
        out = []
        for i, geom in enumerate(geoms or []):
            if not isinstance(geom, Mapping):
                raise ValueError(f"geoms[{i}] must be a dict as returned by env.render_geoms(), got {type(geom)}")
            kind = str(geom.get("type", ""))
            if kind not in GEOM_TYPES:
                raise ValueError(f"geoms[{i}] ({geom.get('name')!r}) has type {kind!r}; expected one of {GEOM_TYPES}")
            size = [float(s) for s in np.asarray(geom.get("size", []), dtype=np.float64).reshape(-1)]
            need = GEOM_SIZES[kind]
            if len(size) < need:
                raise ValueError(f"geoms[{i}] ({geom.get('name')!r}) of type {kind} needs {need} sizes, got {size}")
            entry = {
                "name": str(geom.get("name") or f"geom_{i}"),
                "body": str(geom.get("body", "world")),
                "type": kind,
                "size": size[:need],
                "pos": _floats(geom.get("pos"), [0.0, 0.0, 0.0], 3, i, "pos"),
                "quat": _floats(geom.get("quat"), [1.0, 0.0, 0.0, 0.0], 4, i, "quat"),
                "rgba": _floats(geom.get("rgba"), [0.6, 0.6, 0.6, 1.0], 4, i, "rgba"),
            }
            if kind == "mesh":
                entry["vertices"], entry["faces"] = _mesh_arrays(geom, i)
            out.append(entry)
        render = check_render_spec(render)
        # a path's moving point and a set of points are entities of their own, in world coordinates; named
        # as a body or frame, they would be drawn in that frame's coordinates (and overwrite each other)
        taken = {name: "a body" for name in names}
        taken.update({name: f"a render_spec {section} entry" for section in ("frames", "targets") for name in render[section]})
        for section in ("paths", "points"):
            for name in render[section]:
                if name in taken:
                    raise ValueError(f"render_spec[{section!r}][{name!r}] has the name of {taken[name]}, whose entity "
                                     f"would draw it in that frame's coordinates; give it a name of its own (taken: "
                                     f"{sorted(taken)})")
                taken[name] = f"a render_spec {section} entry"
        return cls(body_names=names, geoms=out, render=render)

    def to_json(self) -> dict:
        return {"body_names": list(self.body_names), "geoms": [dict(g) for g in self.geoms], "render": self.render}

    @classmethod
    def from_json(cls, obj: Mapping) -> "Scene":
        return cls.build(obj.get("body_names"), obj.get("geoms"), obj.get("render"))

    def __bool__(self) -> bool:
        return bool(self.body_names or self.geoms or any(self.render.values()))


def _mesh_arrays(geom: Mapping, i: int) -> tuple[list, list]:
    """A mesh geom's ``vertices`` ``[V, 3]`` (finite, m) and ``faces`` ``[F, 3]`` (indices < V), as lists."""
    label = f"geoms[{i}] ({geom.get('name')!r}, a mesh)"
    try:
        vertices = np.asarray(geom.get("vertices", []), dtype=np.float64)
        faces = np.asarray(geom.get("faces", []), dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{label}: vertices and faces must be numeric arrays [V, 3] and [F, 3] ({exc})") from None
    if vertices.ndim != 2 or vertices.shape[1] != 3 or vertices.shape[0] < 3:
        raise ValueError(f"{label}: vertices must have shape [V, 3] with V >= 3, got {list(vertices.shape)}")
    if not np.isfinite(vertices).all():
        raise ValueError(f"{label}: vertices must be finite")
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.shape[0] < 1:
        raise ValueError(f"{label}: faces must have shape [F, 3] with F >= 1, got {list(faces.shape)}")
    if (faces != np.round(faces)).any() or faces.min() < 0 or faces.max() >= vertices.shape[0]:
        raise ValueError(f"{label}: faces must be integer indices in [0, {vertices.shape[0]}) (its vertices), "
                         f"got values in [{faces.min():g}, {faces.max():g}]")
    return vertices.tolist(), faces.astype(np.int64).tolist()


def _floats(value, default, n, i, what) -> list[float]:
    if value is None:
        return list(default)
    vals = [float(v) for v in np.asarray(value, dtype=np.float64).reshape(-1)]
    if len(vals) != n:
        raise ValueError(f"geoms[{i}]['{what}'] must have {n} entries, got {vals}")
    return vals


@dataclass
class EpisodeRecord:
    """The logged episodes of one iteration, as NumPy arrays.

    Attributes:
        iteration (int): training iteration.
        arrays (dict[str, np.ndarray]): flattened key -> ``[n, ...]`` array (``n`` logged episodes).
        kinds (dict[str, str]): key -> ``"state"`` | ``"control"`` | ``"episode"``.
        dtypes (dict[str, str]): key -> torch dtype name, to restore the logged dtype on reading.
        batch_indices (list[int]): index of each logged episode in the task's batch ``[N]``.
        num_steps (int): ``T`` control steps.
        dt (float): control step (s); state ``s`` is at ``s * dt``, control step ``t`` at ``(t + 1) * dt``.
    """

    iteration: int
    arrays: dict[str, np.ndarray]
    kinds: dict[str, str]
    dtypes: dict[str, str]
    batch_indices: list[int]
    num_steps: int
    dt: float

    @property
    def num_episodes(self) -> int:
        return len(self.batch_indices)

    @property
    def num_dof(self) -> int:
        return int(self.arrays["pos"].shape[-1])

    def state_times(self) -> np.ndarray:
        """``[T + 1]`` times (s) of the state entries."""
        return np.arange(self.num_steps + 1, dtype=np.float64) * self.dt

    def control_times(self) -> np.ndarray:
        """``[T]`` times (s) of the control entries."""
        return np.arange(1, self.num_steps + 1, dtype=np.float64) * self.dt

    def get(self, key: str, k: int) -> np.ndarray | None:
        """Episode ``k``'s array for ``key`` (``None`` if not logged)."""
        a = self.arrays.get(key)
        return None if a is None else a[k]

    def to_tensordict(self) -> TensorDict:
        """TensorDict ``[n]`` with the logged keys, dtypes and shapes (nested keys restored)."""
        td = TensorDict(
            {k: torch.from_numpy(np.ascontiguousarray(a)).to(dtype_from_name(self.dtypes[k])) for k, a in self.arrays.items()},
            batch_size=[self.num_episodes],
        )
        return td.unflatten_keys(".")


def _classify(key: str, shape: Sequence[int], num_steps: int) -> str:
    if key in STATE_KEYS:
        return "state"
    if key in CONTROL_KEYS:
        return "control"
    if len(shape) >= 2 and shape[1] == num_steps + 1:
        return "state"
    if len(shape) >= 2 and shape[1] == num_steps:
        return "control"
    return "episode"


def make_record(
    iteration: int,
    episodes: TensorDictBase,
    *,
    num_episodes: int,
    dt: float,
    episode_indices: Sequence[int] | None = None,
    pos_std: torch.Tensor | None = None,
    vel_std: torch.Tensor | None = None,
    pos_mean: torch.Tensor | None = None,
    vel_mean: torch.Tensor | None = None,
) -> EpisodeRecord:
    """Select the episodes to log and convert them to NumPy once.

    Args:
        iteration (int): training iteration (>= 0).
        episodes (TensorDict): the task's ``run_episodes`` output, batch ``[N]``.
        num_episodes (int): how many to log: the first ``num_episodes`` unless ``episode_indices`` is given.
        dt (float): control step (s).
        episode_indices (sequence of int, optional): explicit batch indices to log.
        pos_std, vel_std (Tensor, optional): ``[N, T, D]`` std of the MP distribution (rad, rad/s).
        pos_mean, vel_mean (Tensor, optional): ``[N, T, D]`` MP mean; the band centre defaults to ``pos_des``.

    Returns:
        EpisodeRecord with ``n = min(num_episodes, N)`` episodes.

    Raises:
        ValueError: a required key is missing or a shape does not match ``[N, T(+1), D]``.
    """
    if not isinstance(episodes, TensorDictBase):
        raise ValueError(f"episodes must be the TensorDict of run_episodes, got {type(episodes).__name__}")
    if episodes.batch_dims != 1:
        raise ValueError(f"episodes must have batch size [N], got {list(episodes.batch_size)}")
    missing = [k for k in REQUIRED_KEYS if k not in episodes.keys()]
    if missing:
        raise ValueError(f"episodes lack the keys {missing}; run_episodes returns {REQUIRED_KEYS} (docs/interfaces.md)")
    if not (isinstance(dt, (int, float)) and dt > 0 and math.isfinite(dt)):
        raise ValueError(f"dt must be a positive control step in s, got {dt!r}")
    n_batch = episodes.batch_size[0]
    pos_des = episodes.get("pos_des")
    if pos_des.dim() != 3:
        raise ValueError(f"pos_des must have shape [N, T, D], got {tuple(pos_des.shape)}")
    _, num_steps, num_dof = pos_des.shape
    if episode_indices is None:
        idx = list(range(min(num_episodes, n_batch)))
    else:
        idx = [int(i) for i in episode_indices]
        bad = [i for i in idx if not 0 <= i < n_batch]
        if bad:
            raise ValueError(f"episode_indices {bad} out of range for a batch of {n_batch} episodes")
    index = torch.as_tensor(idx, dtype=torch.long)
    contiguous = idx == list(range(len(idx)))

    flat = episodes.flatten_keys(".")
    arrays: dict[str, np.ndarray] = {}
    kinds: dict[str, str] = {}
    dtypes: dict[str, str] = {}
    extra = {"pos_std": pos_std, "vel_std": vel_std, "pos_mean": pos_mean, "vel_mean": vel_mean}
    items = [(k, flat.get(k)) for k in flat.keys(include_nested=True, leaves_only=True)]
    items += [(k, v) for k, v in extra.items() if v is not None]
    for key, value in items:
        if not isinstance(value, torch.Tensor):
            continue  # non-tensor leaves (strings) are not logged
        if value.shape[:1] != (n_batch,):
            raise ValueError(f"{key!r} must have batch dim {n_batch} first, got shape {tuple(value.shape)}")
        kind = _classify(key, value.shape, num_steps)
        if kind == "episode" and key not in EPISODE_KEYS and value[0].numel() > MAX_EXTRA_ELEMENTS:
            continue  # e.g. a weight_scale_tril [N, P, P] of the training batch
        expect_t = {"state": num_steps + 1, "control": num_steps}.get(kind)
        if expect_t is not None and (value.dim() < 2 or value.shape[1] != expect_t):
            raise ValueError(
                f"{key!r} must have shape [N, {expect_t}, ...] ({kind} key), got {tuple(value.shape)}"
            )
        if key in ("pos", "vel") + CONTROL_KEYS[:2] + MP_KEYS and tuple(value.shape[2:]) != (num_dof,):
            raise ValueError(f"{key!r} must have shape [N, T(+1), {num_dof}], got {tuple(value.shape)}")
        value = value.detach()
        # a slice when the first episodes are logged; index_select otherwise (tensor[index] is far slower)
        sel = value[: len(idx)] if contiguous else value.index_select(0, index.to(value.device))
        sel = sel.cpu()
        if sel.dtype in (torch.bfloat16, torch.float16):
            dtypes[key] = dtype_name(sel.dtype)
            sel = sel.float()
        else:
            dtypes[key] = dtype_name(sel.dtype)
        arrays[key] = sel.numpy()
        kinds[key] = kind
    return EpisodeRecord(
        iteration=int(iteration),
        arrays=arrays,
        kinds=kinds,
        dtypes=dtypes,
        batch_indices=idx,
        num_steps=int(num_steps),
        dt=float(dt),
    )


def quat_wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    """MuJoCo's (w, x, y, z) -> rerun's / Foxglove's (x, y, z, w), any leading shape."""
    return np.concatenate([q[..., 1:4], q[..., :1]], axis=-1)
