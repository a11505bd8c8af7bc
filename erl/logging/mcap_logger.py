"""MCAP rollout logger: one ``.mcap`` per run, JSON messages with JSON-schema, playable in Foxglove.

Channels (all ``json`` messages, ``jsonschema`` schemas; ``it``/``ep`` = iteration / logged-episode slot):

===========================  =========================  ==============================================================
topic                        schema                     one message per
===========================  =========================  ==============================================================
``/erl/joint_state``         ``erl.JointState``         state step ``s = 0..T``: actual ``position``/``velocity`` [D]; for
                                                        ``s >= 1`` the desired (control step ``s - 1``) and MP std/mean
``/erl/body_poses``          ``erl.BodyPoses``          state step: ``[B, 3]`` positions, ``[B, 4]`` quaternions (w, x, y, z)
``/erl/reward``              ``erl.Reward``             control step ``s = 1..T``: ``reward``, ``done``
``/erl/step_data``           ``erl.StepData``           state step: other time-indexed keys (``observation``, ``action``,
                                                        and a task's own, e.g. a box pose)
``/erl/episode_summary``     ``erl.EpisodeSummary``     episode, written last: success, return, final errors, every
                                                        per-episode key and the layout (kind, dtype, shape) of all keys
``/erl/scene``               ``erl.Scene``              change of ``body_names`` / ``render_geoms()``
``/erl/train``               ``erl.TrainScalar``        ``log_scalar`` call: ``{iteration, name, value}``
``/erl/histogram``           ``erl.Histogram``          ``log_histogram`` call: counts and bin edges
``/erl/hparams``             ``erl.HParams``            ``log_hparams`` call (also an MCAP metadata record ``hparams``)
``/tf``                      ``foxglove.FrameTransforms`` state step: ``ep{k} -> ep{k}/{body}`` of the bodies but
                                                        those that rest there (same pose before and after) and
                                                        of the task's ``render_spec`` frames and paths that are
                                                        not bodies; at the start ``world -> ep{k}`` and the
                                                        targets (``ep{k}/{name}``)
``/scene``                   ``foxglove.SceneUpdate``   episode: ``render_geoms()`` as frame-locked cubes, spheres,
                                                        cylinders (capsule = cylinder + 2 spheres) and triangle
                                                        lists (meshes) in the body frames
===========================  =========================  ==============================================================

Timing: each call of ``log_episodes`` gets a base time ``max(now, end of the previous batch)``; a message at
simulation time ``t`` is logged at ``base + t``, so the logged episodes of one iteration play side by side
(frame ``ep{k}`` is offset by ``k * episode_spacing`` along y) and iterations play one after the other.
Floats are written via ``float()`` so that reading back gives the logged float32 exactly.

Chunks are ZSTD-compressed, ``chunk_size`` bytes (default 64 KiB), and the open chunk is completed after every
``log_episodes`` and ``flush``: a run killed mid-write leaves every earlier episode readable
(:func:`erl.logging.reader.read_mcap` streams the complete chunks and warns).
"""

from __future__ import annotations

import json
import time
import weakref
from pathlib import Path
from typing import Any

import numpy as np
import torch
from mcap.writer import CompressionType, Writer

from erl.logging.base import RolloutLogger
from erl.logging.episode import (
    EpisodeRecord,
    Scene,
    dumps,
    json_float,
    json_floats,
)

__all__ = ["McapLogger", "TOPICS"]

TOPICS = {
    "joint_state": "/erl/joint_state",
    "body_poses": "/erl/body_poses",
    "reward": "/erl/reward",
    "step_data": "/erl/step_data",
    "summary": "/erl/episode_summary",
    "scene": "/erl/scene",
    "train": "/erl/train",
    "histogram": "/erl/histogram",
    "hparams": "/erl/hparams",
    "tf": "/tf",
    "scene_update": "/scene",
}

# Which message field carries which record key (the reader inverts this table).
JOINT_FIELDS = {
    "pos": "position",
    "vel": "velocity",
    "pos_des": "desired_position",
    "vel_des": "desired_velocity",
    "pos_std": "position_std",
    "vel_std": "velocity_std",
    "pos_mean": "mean_position",
    "vel_mean": "mean_velocity",
}
REWARD_FIELDS = {"reward": "reward", "done": "done"}
BODY_FIELDS = {"body_pos": "position", "body_quat": "orientation"}

# ---------------------------------------------------------------------------------------------- schemas
_NUM = {"type": "number"}
_INT = {"type": "integer"}
_NUMS = {"type": ["array", "null"], "items": {"type": ["number", "null"]}}
_HEAD = {"iteration": _INT, "episode": _INT, "step": _INT, "sim_time": {"type": "number", "description": "s"}}
_VEC3 = {"title": "foxglove.Vector3", "type": "object",
         "properties": {"x": _NUM, "y": _NUM, "z": _NUM}}
_QUAT = {"title": "foxglove.Quaternion", "type": "object",
         "properties": {"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM}}
_POSE = {"title": "foxglove.Pose", "type": ["object", "null"],
         "properties": {"position": _VEC3, "orientation": _QUAT}}
_TIME = {"type": "object", "title": "time",
         "properties": {"sec": {"type": "integer", "minimum": 0},
                        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}


def _obj(title: str, description: str, props: dict) -> dict:
    return {"title": title, "description": description, "type": "object", "properties": props}


SCHEMAS: dict[str, tuple[str, dict]] = {
    "joint_state": ("erl.JointState", _obj("erl.JointState", "Actual and desired joint state (rad, rad/s)", {
        **_HEAD, **{f: _NUMS for f in JOINT_FIELDS.values()}})),
    "body_poses": ("erl.BodyPoses", _obj("erl.BodyPoses", "Body poses in the world, quaternions (w, x, y, z)", {
        **_HEAD, "position": {"type": "array", "items": _NUMS},
        "orientation": {"type": "array", "items": _NUMS}})),
    "reward": ("erl.Reward", _obj("erl.Reward", "Reward of a control step", {
        **_HEAD, "reward": _NUM, "done": {"type": "boolean"}})),
    "step_data": ("erl.StepData", _obj("erl.StepData", "Other time-indexed keys at a state step", {
        **_HEAD, "state": {"type": "object"}, "control": {"type": "object"}})),
    "summary": ("erl.EpisodeSummary", _obj("erl.EpisodeSummary", "Outcome, per-episode keys and layout", {
        "iteration": _INT, "episode": _INT, "batch_index": _INT, "num_steps": _INT, "dt": _NUM,
        "success": {"type": ["boolean", "null"]}, "episode_return": {"type": ["number", "null"]},
        "final_pos_error": {"type": ["number", "null"]}, "final_rot_error": {"type": ["number", "null"]},
        "episode_data": {"type": "object"}, "layout": {"type": "object"}})),
    "scene": ("erl.Scene", _obj("erl.Scene", "Body names and render geoms (MuJoCo size convention)", {
        "iteration": _INT, "body_names": {"type": "array", "items": {"type": "string"}},
        "geoms": {"type": "array", "items": {"type": "object"}}})),
    "train": ("erl.TrainScalar", _obj("erl.TrainScalar", "Training scalar", {
        "iteration": _INT, "name": {"type": "string"}, "value": {"type": ["number", "null"]}})),
    "histogram": ("erl.Histogram", _obj("erl.Histogram", "Histogram of logged values", {
        "iteration": _INT, "name": {"type": "string"}, "counts": {"type": "array", "items": _INT},
        "edges": _NUMS})),
    "hparams": ("erl.HParams", _obj("erl.HParams", "Run configuration", {"hparams": {"type": "object"}})),
    "scene_update": ("foxglove.SceneUpdate", {
        "title": "foxglove.SceneUpdate",
        "description": "An update to the entities displayed in a 3D scene",
        "type": "object",
        "properties": {
            "deletions": {"type": "array", "items": {"type": "object"}},
            "entities": {"type": "array", "items": {
                "title": "foxglove.SceneEntity", "type": "object",
                "properties": {
                    "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"},
                    "lifetime": {"type": "object", "title": "duration",
                                 "properties": {"sec": _INT, "nsec": {"type": "integer", "minimum": 0}}},
                    "frame_locked": {"type": "boolean"},
                    "metadata": {"type": "array", "items": {"type": "object"}},
                    **{f: {"type": "array", "items": {"type": "object"}} for f in (
                        "arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models")},
                },
            }},
        },
    }),
    "tf": ("foxglove.FrameTransforms", {
        "title": "foxglove.FrameTransforms",
        "description": "An array of FrameTransform messages",
        "type": "object",
        "properties": {"transforms": {"type": "array", "description": "Array of transforms", "items": {
            "title": "foxglove.FrameTransform",
            "description": "A transform between two reference frames in 3D space",
            "type": "object",
            "properties": {
                "timestamp": {**_TIME, "description": "Timestamp of transform"},
                "parent_frame_id": {"type": "string", "description": "Name of the parent frame"},
                "child_frame_id": {"type": "string", "description": "Name of the child frame"},
                "translation": {**_VEC3, "description": "Translation component of the transform"},
                "rotation": {**_QUAT, "description": "Rotation component of the transform"},
            },
        }}},
    }),
}


_IDENTITY = [1.0, 0.0, 0.0, 0.0]


def _vec3(v) -> dict:
    return {"x": v[0], "y": v[1], "z": v[2]}


def _quat_wxyz(q) -> dict:
    return {"x": q[1], "y": q[2], "z": q[3], "w": q[0]}


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (bool, int, str)) or value is None:
        return value
    if isinstance(value, float):
        return json_float(value)
    if isinstance(value, (np.ndarray, torch.Tensor)):
        return json_floats(np.asarray(value.cpu() if isinstance(value, torch.Tensor) else value))
    if isinstance(value, (np.generic,)):
        return _jsonable(value.item())
    return str(value)


_TF_TEMPLATE = (
    '{"timestamp":{"sec":%d,"nsec":%d},"parent_frame_id":%s,"child_frame_id":%s,'
    '"translation":{"x":%r,"y":%r,"z":%r},"rotation":{"x":%r,"y":%r,"z":%r,"w":%r}}'
)


_TF_TEMPLATE_STR = _TF_TEMPLATE.replace("%r", "%s")
_BODIES_TEMPLATE = '{"iteration":%d,"episode":%d,"step":%d,"sim_time":%r,"position":%s,"orientation":%s}'


class _File:
    """The output file, written unbuffered so that ``good`` is always where the file's last complete
    record ends: the MCAP writer writes whole records per call. After a failed write (a full disk),
    :meth:`seal` cuts the partial record off and ends the file with a footer, which mcap's writer
    cannot do itself once its stream has failed."""

    def __init__(self, path: Path):
        self.path = path
        self.raw = open(path, "xb", buffering=0)
        self.good = 0

    def write(self, data) -> int:
        view = memoryview(data).cast("B")
        done = 0
        while done < len(view):  # an unbuffered write may be short: a disk filling up writes part of it
            done += self.raw.write(view[done:])
        self.good += done
        return done

    def tell(self) -> int:
        return self.good

    def flush(self) -> None:
        pass  # unbuffered

    def close(self) -> None:
        self.raw.close()

    def seal(self) -> bool:
        """After a failed write: drop the partial record and end the file with an empty summary
        (``DataEnd`` + ``Footer`` + magic), so every MCAP reader reads the records before it.
        Returns whether the footer fits; if not, the file ends at its last complete record."""
        from mcap.data_stream import RecordBuilder
        from mcap.records import DataEnd, Footer
        from mcap.writer import MCAP0_MAGIC

        self.raw.truncate(self.good)  # frees the partial record's blocks
        self.raw.seek(self.good)
        builder = RecordBuilder()
        DataEnd(data_section_crc=0).write(builder)  # 0: not computed
        Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(builder)
        tail = memoryview(builder.end() + MCAP0_MAGIC)
        try:
            done = 0
            while done < len(tail):
                done += self.raw.write(tail[done:])
            return True
        except OSError:
            self.raw.truncate(self.good)
            return False


class _Sink:
    """An MCAP writer over a file, with the channels registered once."""

    def __init__(self, path: Path, chunk_size: int):
        self.file = _File(path)
        self.writer = Writer(self.file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self.writer.start(profile="", library="erl")
        self.channels: dict[str, int] = {}
        for name, (schema_name, schema) in SCHEMAS.items():
            sid = self.writer.register_schema(schema_name, "jsonschema", json.dumps(schema).encode())
            self.channels[name] = self.writer.register_channel(TOPICS[name], "json", sid)
        self.closed = False

    def write(self, channel: str, log_time: int, obj: dict) -> None:
        self.writer.add_message(self.channels[channel], log_time=log_time, data=dumps(obj), publish_time=log_time)

    def write_raw(self, channel: str, log_time: int, data: bytes) -> None:
        self.writer.add_message(self.channels[channel], log_time=log_time, data=data, publish_time=log_time)

    def flush(self) -> None:
        self.writer.flush()  # completes the open chunk and flushes the file

    def close_quietly(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - at interpreter exit, nothing left to report to
            pass

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        try:
            self.writer.finish()
        finally:
            self.file.close()


class McapLogger(RolloutLogger):
    """Log rollouts and training scalars to one ``.mcap`` file per run (Foxglove-compatible).

    Same interface as :class:`~erl.logging.RerunLogger`: TorchRL's ``Logger`` (``log_scalar``,
    ``log_hparams``, ``log_histogram``, ``log_video``) plus :meth:`log_episodes`. See the module docstring for
    the channels; :func:`erl.logging.reader.read_mcap` reads the episodes back as tensors.

    Args:
        run_dir (str or Path): run directory; the file is ``run_dir/rollouts.mcap``.
        log_every (int): log episodes every ``log_every`` iterations. Default 10.
        num_episodes (int): episodes logged per logged iteration. Default 4.
        dt (float, optional): control step (s), ``env.dt``.
        chunk_size (int): bytes per MCAP chunk before it is compressed and written. Default 64 KiB.
        flush_interval (float): a ``log_scalar`` completes the open chunk if the last flush is older (s).
            Default 5 s, so a killed run loses at most the last seconds of scalars.
        episode_spacing (float): y offset (m) between the ``ep{k}`` frames in ``/tf``. Default 1.0.
        exp_name (str), filename (str, optional): see :class:`~erl.logging.base.RolloutLogger`.

    Examples:
        >>> logger = McapLogger("runs/demo", log_every=10, num_episodes=4, dt=env.dt)  # doctest: +SKIP
        >>> logger.log_episodes(it, out, geoms=env.render_geoms(), body_names=env.body_names)  # doctest: +SKIP
        >>> logger.log_scalar("train/success_rate", 0.5, step=it)  # doctest: +SKIP
        >>> logger.close()  # doctest: +SKIP
    """

    suffix = ".mcap"

    def __init__(
        self,
        run_dir: str | Path,
        log_every: int = RolloutLogger.LOG_EVERY,
        num_episodes: int = RolloutLogger.NUM_EPISODES,
        *,
        dt: float | None = None,
        chunk_size: int = 64 * 1024,
        flush_interval: float = 5.0,
        episode_spacing: float = 1.0,
        exp_name: str = "erl",
        filename: str | None = None,
    ) -> None:
        self.chunk_size = int(chunk_size)
        self.flush_interval = float(flush_interval)
        self._last_flush = time.monotonic()
        self.episode_spacing = float(episode_spacing)
        self._clock = 0
        self._last_scene: dict | None = None
        super().__init__(run_dir, log_every, num_episodes, dt=dt, exp_name=exp_name, filename=filename)

    # ------------------------------------------------------------------ sink
    def _open(self) -> _Sink:
        sink = _Sink(self.path, self.chunk_size)
        # finish the file if the logger is dropped or the interpreter exits without close()
        self._finalizer = weakref.finalize(self, sink.close_quietly)
        return sink

    def _maybe_flush(self) -> None:
        now = time.monotonic()
        if now - self._last_flush >= self.flush_interval:
            self._sink.flush()
            self._last_flush = now

    @property
    def _sink(self) -> _Sink:
        return self.experiment

    def _now(self, at_least: int = 0) -> int:
        self._clock = max(time.time_ns(), self._clock, at_least)
        return self._clock

    def _flush(self) -> None:
        self._sink.flush()

    def _on_fatal(self) -> None:
        # a record may be half written: cut it off and end the file with a footer where it fits
        if not self._sink.closed:
            self._sink.closed = True
            try:
                self._sink.file.seal()
            finally:
                self._sink.file.close()

    def _close(self) -> None:
        if self.failed:
            self._on_fatal()
        else:
            self._sink.close()

    # ------------------------------------------------------------------ scalars & co
    def _write_scalar(self, name: str, value: float, iteration: int) -> None:
        self._sink.write("train", self._now(), {"iteration": iteration, "name": name, "value": json_float(value)})
        self._maybe_flush()

    def _write_hparams(self, cfg: dict) -> None:
        cfg = _jsonable(cfg)
        self._sink.write("hparams", self._now(), {"hparams": cfg})
        self._sink.writer.add_metadata("hparams", {str(k): json.dumps(v) for k, v in cfg.items()})

    def _write_histogram(self, name: str, values: np.ndarray, bins: int, iteration: int) -> None:
        values = values[np.isfinite(values)]
        counts, edges = np.histogram(values, bins=bins) if values.size else (np.zeros(0, np.int64), np.zeros(0))
        self._sink.write("histogram", self._now(), {
            "iteration": iteration, "name": name, "counts": counts.tolist(), "edges": edges.tolist()})

    def _write_video(self, name: str, video: torch.Tensor, iteration: int) -> None:
        self._warn_once("video", "McapLogger does not store videos (log them with RerunLogger); ignored")

    # ------------------------------------------------------------------ episodes
    def _write_episodes(self, record: EpisodeRecord, scene: Scene) -> None:
        sink, it, T, dt = self._sink, record.iteration, record.num_steps, record.dt
        base = self._now(self._clock + 1_000_000)  # 1 ms after the previous batch ended
        self._clock = base + int(round(T * dt * 1e9))
        stamp = [base + int(round(s * dt * 1e9)) for s in range(T + 1)]
        sim_time = [s * dt for s in range(T + 1)]

        scene_json = scene.to_json()
        if scene and scene_json != self._last_scene:
            sink.write("scene", base, {"iteration": it, **scene_json})
            self._last_scene = scene_json

        kinds = record.kinds
        other_state = [k for k, kind in kinds.items()
                       if kind == "state" and k not in JOINT_FIELDS and k not in BODY_FIELDS]
        other_control = [k for k, kind in kinds.items()
                         if kind == "control" and k not in JOINT_FIELDS and k not in REWARD_FIELDS]
        body_names = scene.body_names
        render = scene.render
        # the task's moving frames and paths (/tf children of ep{k}) and targets (fixed per episode)
        moving = {name: (e["position"], e["orientation"]) for name, e in render["frames"].items()
                  if name not in body_names and e["position"] in record.arrays}
        moving.update({name: (key, None) for name, key in render["paths"].items()
                       if name not in body_names and key in record.arrays and name not in moving})
        targets = {name: e for name, e in render["targets"].items()
                   if name not in body_names and e["position"] in record.arrays}
        pose_keys = {"body_pos", "body_quat"} | {key for pair in moving.values() for key in pair if key}

        frame_json = {}
        for k in range(record.num_episodes):
            lists = {key: json_floats(a[k]) for key, a in record.arrays.items() if kinds[key] != "episode"}
            finite = all(np.isfinite(a[k]).all() for key, a in record.arrays.items() if key in pose_keys)

            fast_bodies = finite and "body_pos" in lists and "body_quat" in lists
            if fast_bodies:
                pstr = [[[repr(x) for x in p] for p in step] for step in lists["body_pos"]]  # [T+1][B][3]
                qstr = [[[repr(x) for x in q] for q in step] for step in lists["body_quat"]]  # [T+1][B][4]

                def held(b: int, s: int) -> bool:
                    """Whether body ``b`` rests at step ``s`` (the pose of the steps before and after): its /tf
                    there is left out, as Foxglove interpolates between the transforms around it (the
                    bodies welded to the world, resting objects); /erl/body_poses keeps every step."""
                    return pstr[s - 1][b] == pstr[s][b] == pstr[s + 1][b] and qstr[s - 1][b] == qstr[s][b] == qstr[s + 1][b]

            def head(s: int) -> dict:
                return {"iteration": it, "episode": k, "step": s, "sim_time": sim_time[s]}

            frame = f"ep{k}"
            fixed = [self._tf(base, "world", frame, [0.0, k * self.episode_spacing, 0.0], [1.0, 0.0, 0.0, 0.0])]
            for name, entry in targets.items():
                quat = record.get(entry["orientation"] or "", k)
                fixed.append(self._tf(base, frame, f"{frame}/{name}", json_floats(record.get(entry["position"], k)),
                                      _IDENTITY if quat is None else json_floats(quat)))
            sink.write("tf", base, {"transforms": fixed})
            if scene.geoms:
                sink.write("scene_update", base, _scene_update(base, frame, scene,
                                                               set(body_names) | set(moving) | set(targets)))

            for s in range(T + 1):
                t_ns = stamp[s]
                msg = head(s)
                for key, fld in JOINT_FIELDS.items():
                    if key in lists:
                        if kinds[key] == "state":
                            msg[fld] = lists[key][s]
                        else:
                            msg[fld] = lists[key][s - 1] if s >= 1 else None
                sink.write("joint_state", t_ns, msg)

                tfs = []  # the step's transforms, one /tf message
                for name, (pos_key, quat_key) in moving.items():
                    q = lists[quat_key][s] if quat_key in lists else _IDENTITY
                    tfs.append(self._tf_json(t_ns, *self._frames(frame_json, frame, name), lists[pos_key][s], q, finite))

                if fast_bodies:  # format each float once, for /erl/body_poses and /tf
                    ps, qs = pstr[s], qstr[s]
                    data = _BODIES_TEMPLATE % (it, k, s, sim_time[s], "[" + ",".join(f"[{','.join(p)}]" for p in ps)
                                               + "]", "[" + ",".join(f"[{','.join(q)}]" for q in qs) + "]")
                    sink.write_raw("body_poses", t_ns, data.encode())
                    sec, nsec = t_ns // 1_000_000_000, t_ns % 1_000_000_000
                    for b, (p, q) in enumerate(zip(ps, qs)):
                        if 0 < s < T and held(b, s):
                            continue
                        name = body_names[b] if b < len(body_names) else f"body_{b}"
                        parent_json, child_json = self._frames(frame_json, frame, name)
                        tfs.append(_TF_TEMPLATE_STR % (sec, nsec, parent_json, child_json, p[0], p[1], p[2], q[1], q[2],
                                                       q[3], q[0]))
                elif "body_pos" in lists:
                    bpos = lists["body_pos"][s]
                    bquat = lists["body_quat"][s] if "body_quat" in lists else None
                    sink.write("body_poses", t_ns, {**head(s), "position": bpos, "orientation": bquat})
                    for b, p in enumerate(bpos):
                        name = body_names[b] if b < len(body_names) else f"body_{b}"
                        q = bquat[b] if bquat is not None else _IDENTITY
                        tfs.append(self._tf_json(t_ns, *self._frames(frame_json, frame, name), p, q, finite))
                if tfs:
                    sink.write_raw("tf", t_ns, ('{"transforms":[' + ",".join(tfs) + "]}").encode())

                if s >= 1:
                    sink.write("reward", t_ns, {**head(s), **{fld: lists[key][s - 1]
                                                              for key, fld in REWARD_FIELDS.items() if key in lists}})
                if other_state or other_control:
                    sink.write("step_data", t_ns, {
                        **head(s),
                        "state": {key: lists[key][s] for key in other_state},
                        "control": {key: lists[key][s - 1] for key in other_control} if s >= 1 else {},
                    })

            sink.write("summary", stamp[-1], self._summary(record, k))
        sink.flush()
        self._last_flush = time.monotonic()

    @staticmethod
    def _tf(t_ns: int, parent: str, child: str, p, q_wxyz) -> dict:
        return {
            "timestamp": {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000},
            "parent_frame_id": parent,
            "child_frame_id": child,
            "translation": _vec3(p),
            "rotation": _quat_wxyz(q_wxyz),
        }

    def _tf_json(self, t_ns: int, parent_json: str, child_json: str, p, q_wxyz, finite: bool) -> str:
        """A ``foxglove.FrameTransform`` as JSON; formatted directly when finite (json.dumps is the hot spot)."""
        if finite:  # %r of a finite float is exactly what json.dumps writes
            return _TF_TEMPLATE % (t_ns // 1_000_000_000, t_ns % 1_000_000_000, parent_json, child_json,
                                   p[0], p[1], p[2], q_wxyz[1], q_wxyz[2], q_wxyz[3], q_wxyz[0])
        return dumps(self._tf(t_ns, json.loads(parent_json), json.loads(child_json), p, q_wxyz)).decode()

    @staticmethod
    def _frames(cache: dict, frame: str, name: str) -> tuple[str, str]:
        key = (frame, name)
        if key not in cache:
            cache[key] = (json.dumps(frame), json.dumps(f"{frame}/{name}"))
        return cache[key]

    @staticmethod
    def _summary(record: EpisodeRecord, k: int) -> dict:
        def scalar(key: str):
            a = record.get(key, k)
            if a is None or a.size != 1:
                return None
            v = a.reshape(()).item()
            return v if isinstance(v, bool) else json_float(v)

        return {
            "iteration": record.iteration,
            "episode": k,
            "batch_index": record.batch_indices[k],
            "num_steps": record.num_steps,
            "dt": record.dt,
            "success": scalar("success"),
            "episode_return": scalar("episode_return"),
            "final_pos_error": scalar("final_pos_error"),
            "final_rot_error": scalar("final_rot_error"),
            "episode_data": {key: json_floats(a[k]) for key, a in record.arrays.items()
                             if record.kinds[key] == "episode"},
            "layout": {key: {"kind": record.kinds[key], "dtype": record.dtypes[key], "shape": list(a.shape[1:])}
                       for key, a in record.arrays.items()},
        }


def _scene_update(t_ns: int, frame: str, scene: Scene, frames: set[str]) -> dict:
    """A ``foxglove.SceneUpdate`` drawing ``render_geoms()`` in the body frames of episode ``frame``.

    One frame-locked entity per body (id ``{frame}/{body}``), so the geometry follows ``/tf``. MuJoCo sizes
    (half-extents, radius and half-length) become Foxglove's full sizes; a capsule is a cylinder and two spheres,
    a mesh an indexed triangle list.
    """
    stamp = {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}
    entities: dict[str, dict] = {}
    for geom in scene.geoms:
        # a body with a /tf frame, else the episode frame (the world, offset by the episode spacing)
        frame_id = f"{frame}/{geom['body']}" if geom["body"] in frames else frame
        ent = entities.setdefault(frame_id, {
            "timestamp": stamp, "frame_id": frame_id, "id": frame_id, "lifetime": {"sec": 0, "nsec": 0},
            "frame_locked": True, "metadata": [], "arrows": [], "cubes": [], "spheres": [], "cylinders": [],
            "lines": [], "triangles": [], "texts": [], "models": []})
        r, g, b, a = geom["rgba"]
        color = {"r": r, "g": g, "b": b, "a": a}
        pos, quat = geom["pos"], geom["quat"]
        pose = {"position": _vec3(pos), "orientation": _quat_wxyz(quat)}
        size = geom["size"]
        kind = geom["type"]
        if kind == "mesh":  # an indexed triangle list in the geom's frame
            ent["triangles"].append({"pose": pose, "points": [_vec3(v) for v in geom["vertices"]], "color": color,
                                     "colors": [], "indices": [i for face in geom["faces"] for i in face]})
        elif kind == "box":
            ent["cubes"].append({"pose": pose, "size": _vec3([2 * x for x in size]), "color": color})
        elif kind in ("sphere", "ellipsoid"):
            full = [2 * size[0]] * 3 if kind == "sphere" else [2 * x for x in size]
            ent["spheres"].append({"pose": pose, "size": _vec3(full), "color": color})
        else:  # cylinder or capsule: radius, half-length along the geom's z
            radius, half = size
            ent["cylinders"].append({"pose": pose, "size": _vec3([2 * radius, 2 * radius, 2 * half]),
                                     "bottom_scale": 1.0, "top_scale": 1.0, "color": color})
            if kind == "capsule":
                axis = _rotate(quat, [0.0, 0.0, half])
                for sign in (1.0, -1.0):
                    cap = {"position": _vec3([p + sign * d for p, d in zip(pos, axis)]),
                           "orientation": _quat_wxyz(quat)}
                    ent["spheres"].append({"pose": cap, "size": _vec3([2 * radius] * 3), "color": color})
    return {"deletions": [], "entities": list(entities.values())}


def _rotate(q_wxyz, v) -> list[float]:
    """Rotate ``v`` by the unit quaternion ``q`` (w, x, y, z)."""
    w, x, y, z = q_wxyz
    t = [2 * (y * v[2] - z * v[1]), 2 * (z * v[0] - x * v[2]), 2 * (x * v[1] - y * v[0])]
    return [v[0] + w * t[0] + (y * t[2] - z * t[1]),
            v[1] + w * t[1] + (z * t[0] - x * t[2]),
            v[2] + w * t[2] + (x * t[1] - y * t[0])]
