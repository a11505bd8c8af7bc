"""Rerun rollout logger: 3D scene, joint profiles with the MP's ± 2σ band, rewards and training curves.

One ``.rrd`` per run (``run_dir/rollouts.rrd``), optionally streamed to a viewer as well, written through a
``rerun.RecordingStream`` of its own (never rerun's global recording).

Timelines: ``iteration`` (sequence) on everything; ``sim_time`` (duration, s, restarting at 0 in each episode)
on the per-step data of an episode. State ``s`` is at ``s * dt``, control step ``t`` at ``(t + 1) * dt``.

Entity layout (``{i}`` = iteration, zero-padded to 6 digits; ``{k}`` = logged-episode slot; ``{d}`` = joint)::

    /curves/<tag>                                   Scalars on `iteration` (log_scalar: train/success_rate, loss/...)
    /curves/logged_episodes/ep_{k}/<stat>           return, success, final_pos_error, final_rot_error (and a
                                                    physics change's time and factor) of slot k
    /rollouts/iter_{i}/summary                      TextDocument (markdown table of the logged episodes)
    /rollouts/iter_{i}/ep_{k}                       static Transform3D: episode k offset by k * episode_spacing in y
        scene/<body>                                Transform3D per state step (body_pos, body_quat)
        scene/<body>/<geom>                         static Transform3D (geom pose in the body) + Boxes3D /
                                                    Capsules3D / Cylinders3D / Ellipsoids3D / Mesh3D
                                                    (render_geoms())
        scene/<frame>                               Transform3D per state step of a render_spec frame that is not
                                                    a body (box pushing: the box); its geoms below it
        scene/<target>                              static Transform3D of a render_spec target + wireframe marker
                                                    unless geoms draw it (box pushing: the goal)
        scene/<path>_path, scene/<path>             static LineStrips3D of a render_spec path, and Points3D moving
                                                    along it (box pushing: the rod tip)
        scene/<points>                              static Points3D of render_spec points (via-point: the via-points)
        joints/pos/q{d}/actual                      Scalars, actual joint position (rad) at the T+1 states
        joints/pos/q{d}/mp                          Scalars [desired, mean + 2σ, mean - 2σ] at the T controls
        joints/vel/q{d}/actual, joints/vel/q{d}/mp  the same for velocities (rad/s)
        joints/vel/q{d}/replan                      SeriesPoints: the measured velocity at each replanning point
                                                    (episodes with ``replan_step``, erl.collect.replanning_env)
        joints/vel/q{d}/change                      SeriesPoints: the velocity at the state where the box's physics
                                                    changed (episodes with ``change_time``, tasks.box_pushing.change)
        reward                                      Scalars, reward per control step
    /hparams                                        static TextDocument (log_hparams)
    /histograms/<tag>, /media/<tag>                 BarChart, Image (log_histogram, log_video)

Each logged iteration has its own subtree, so iterations never overwrite each other. The default blueprint
(:func:`make_blueprint`) shows the latest logged iteration: 3D view, joint position and joint velocity panels
(a tab per episode, a plot per joint) and the training curves; pick another ``iter_*`` in the viewer's
blueprint panel or replay it with ``python -m erl.replay RUN --iteration I``.
"""

from __future__ import annotations

import colorsys
import logging
import shutil
import subprocess
import uuid
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import torch

from erl.logging.base import RolloutLogger
from erl.logging.episode import EpisodeRecord, Scene, quat_wxyz_to_xyzw
from erl.logging.viewer import DEFAULT_BIND, DEFAULT_PORT, check_bind, grpc_url, has_display, spawn_viewer

__all__ = ["RerunLogger", "log_record", "make_blueprint", "rollout_path"]

DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"

log = logging.getLogger(__name__)


def rollout_path(iteration: int, episode: int | None = None) -> str:
    """Entity path of a logged iteration (``/rollouts/iter_000010``) or of one of its episodes."""
    root = f"/rollouts/iter_{int(iteration):06d}"
    return root if episode is None else f"{root}/ep_{int(episode)}"


def _part(name: str) -> str:
    return rr.escape_entity_path_part(str(name))


def _tag_path(prefix: str, name: str) -> str:
    return prefix + "/" + "/".join(_part(p) for p in str(name).split("/") if p)


def _palette(n: int) -> np.ndarray:
    """``n`` distinct RGB colors (uint8)."""
    return np.array(
        [[int(255 * c) for c in colorsys.hsv_to_rgb((j / max(n, 1)) % 1.0, 0.75, 0.9)] for j in range(n)],
        dtype=np.uint8,
    )


def _rgba(rgba) -> list[int]:
    return [int(round(255 * min(max(float(c), 0.0), 1.0))) for c in rgba]


# ------------------------------------------------------------------------------------------ blueprint
def make_blueprint(iteration: int | None = None, num_episodes: int | Sequence[int] = 0,
                   num_dof: int = 0) -> rrb.Blueprint:
    """Default layout: 3D view and training curves | joint positions | joint velocities.

    Args:
        iteration (int, optional): logged iteration to show; ``None`` before any episode was logged.
        num_episodes (int or list[int]): logged episodes ``0..n-1``, or their slots (one tab each).
        num_dof (int): joints (one plot each).
    """
    slots = list(range(num_episodes)) if isinstance(num_episodes, int) else [int(k) for k in num_episodes]
    if iteration is None:
        scene_view = rrb.Spatial3DView(name="rollout 3D", origin="/rollouts")
        pos_panel = rrb.TimeSeriesView(name="joint positions", origin="/rollouts", contents=[])
        vel_panel = rrb.TimeSeriesView(name="joint velocities", origin="/rollouts", contents=[])
        reward_view = rrb.TimeSeriesView(name="reward per step", origin="/rollouts", contents=[])
        summary_view = rrb.TextDocumentView(name="episodes", origin="/rollouts", contents=[])
    else:
        root = rollout_path(iteration)
        scene_view = rrb.Spatial3DView(name=f"rollout 3D (iteration {iteration})", origin=root)

        def joint_panel(kind: str, title: str):
            tabs = []
            for k in slots:
                ep = rollout_path(iteration, k)
                plots = [rrb.TimeSeriesView(name=f"q{d}", origin=f"{ep}/joints/{kind}/q{d}") for d in range(num_dof)]
                tabs.append(rrb.Grid(*plots, name=f"ep {k}") if plots else
                            rrb.TimeSeriesView(name=f"ep {k}", origin=f"{ep}/joints/{kind}"))
            return rrb.Tabs(*tabs, name=title) if tabs else rrb.TimeSeriesView(name=title, contents=[])

        pos_panel = joint_panel("pos", "joint positions (rad): actual, desired, MP ± 2σ")
        vel_panel = joint_panel("vel", "joint velocities (rad/s): actual, desired, MP ± 2σ")
        reward_view = rrb.TimeSeriesView(name="reward per step", origin=root,
                                         contents=[f"{rollout_path(iteration, k)}/reward" for k in slots])
        summary_view = rrb.TextDocumentView(name="episodes", origin=f"{root}/summary")
    curves = rrb.TimeSeriesView(name="training curves", origin="/curves")
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(scene_view, rrb.Tabs(curves, reward_view, summary_view), row_shares=[3, 2]),
            pos_panel,
            vel_panel,
            column_shares=[4, 3, 3],
        ),
        rrb.TimePanel(timeline="sim_time"),
    )


# ------------------------------------------------------------------------------------------ episodes
def log_record(
    rec: rr.RecordingStream,
    record: EpisodeRecord,
    scene: Scene,
    *,
    episode_spacing: float = 1.0,
    slots: Sequence[int] | None = None,
) -> None:
    """Log one iteration's episodes into ``rec`` with the layout of the module docstring.

    Used by :class:`RerunLogger` and by ``erl.replay`` (on episodes read back from MCAP).

    Args:
        rec: the recording.
        record: the episodes.
        scene: body names and geoms.
        episode_spacing (float): y offset (m) between episodes.
        slots (list[int], optional): the ``ep_{k}`` slot of each episode; default ``0..n-1``.
    """
    slots = list(range(record.num_episodes)) if slots is None else [int(k) for k in slots]
    it, T = record.iteration, record.num_steps
    t_state, t_ctrl = record.state_times(), record.control_times()
    idx_state = [rr.TimeColumn("iteration", sequence=np.full(T + 1, it)), rr.TimeColumn("sim_time", duration=t_state)]
    idx_ctrl = [rr.TimeColumn("iteration", sequence=np.full(T, it)), rr.TimeColumn("sim_time", duration=t_ctrl)]
    rows = []
    for k, slot in enumerate(slots):
        ep = rollout_path(it, slot)
        rec.log(ep, rr.Transform3D(translation=[0.0, slot * episode_spacing, 0.0]), static=True)
        _log_scene(rec, f"{ep}/scene", record, k, scene, idx_state)
        _log_joints(rec, f"{ep}/joints", record, k, idx_state, idx_ctrl)
        reward = record.get("reward", k)
        rec.log(f"{ep}/reward", rr.SeriesLines(names=[f"reward ep {slot}"],
                                               colors=_palette(max(4, slot + 1))[slot:slot + 1]), static=True)
        rec.send_columns(f"{ep}/reward", indexes=idx_ctrl,
                         columns=rr.Scalars.columns(scalars=reward.astype(np.float64).reshape(T, -1)[:, 0]))
        rows.append(_summary_row(record, k, slot))
        rec.reset_time()
        rec.set_time("iteration", sequence=it)
        for stat, value in rows[-1].items():
            if stat in ("episode", "batch index") or value is None:
                continue
            rec.log(_tag_path(f"/curves/logged_episodes/ep_{slot}", stat.replace(" ", "_")), rr.Scalars(float(value)))
    rec.log(f"{rollout_path(it)}/summary", rr.TextDocument(_summary_markdown(it, rows), media_type="text/markdown"),
            static=True)
    rec.reset_time()


def _summary_row(record: EpisodeRecord, k: int, slot: int) -> dict[str, Any]:
    def scalar(key):
        a = record.get(key, k)
        return None if a is None or a.size != 1 else a.reshape(()).item()

    return {
        "episode": slot,
        "batch index": record.batch_indices[k],
        "success": scalar("success"),
        "return": scalar("episode_return"),
        "final pos error": scalar("final_pos_error"),
        "final rot error": scalar("final_rot_error"),
        **({"change time": scalar("change_time"), "change factor": scalar("change_factor")}
           if record.get("change_time", k) is not None else {}),  # tasks.box_pushing.change
    }


def _summary_markdown(iteration: int, rows: list[dict]) -> str:
    if not rows:
        return f"# iteration {iteration}\n\nno episodes"
    cols = list(rows[0])
    fmt = lambda v: "–" if v is None else (str(v) if isinstance(v, (bool, int)) else f"{v:.4g}")  # noqa: E731
    lines = [f"# iteration {iteration}", "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(fmt(r[c]) for c in cols) + " |" for r in rows]
    lines += ["", "errors: position in m, rotation in rad" + ("; change time in s, the factor multiplies the box's "
                                                             "friction or mass" if "change time" in cols else "")]
    return "\n".join(lines)


def _log_joints(rec, root: str, record: EpisodeRecord, k: int, idx_state, idx_ctrl) -> None:
    colors = _palette(record.num_dof)
    light = (colors.astype(np.float64) * 0.45 + 255 * 0.55).astype(np.uint8)
    for kind, actual_key, des_key, std_key, mean_key, unit in (
        ("pos", "pos", "pos_des", "pos_std", "pos_mean", "rad"),
        ("vel", "vel", "vel_des", "vel_std", "vel_mean", "rad/s"),
    ):
        actual = record.get(actual_key, k).astype(np.float64)  # [T+1, D]
        desired = record.get(des_key, k).astype(np.float64)  # [T, D]
        std = record.get(std_key, k)
        mean = record.get(mean_key, k)
        centre = desired if mean is None else mean.astype(np.float64)
        for d in range(record.num_dof):
            base = f"{root}/{kind}/q{d}"
            rec.log(f"{base}/actual", rr.SeriesLines(names=[f"q{d} actual ({unit})"], colors=colors[d:d + 1],
                                                     widths=[2.0]), static=True)
            rec.send_columns(f"{base}/actual", indexes=idx_state, columns=rr.Scalars.columns(scalars=actual[:, d]))
            if std is None:
                rec.log(f"{base}/mp", rr.SeriesLines(names=[f"q{d} desired"], colors=light[d:d + 1], widths=[1.5]),
                        static=True)
                values = desired[:, d]
            else:
                band = 2.0 * std[:, d].astype(np.float64)
                rec.log(f"{base}/mp", rr.SeriesLines(names=[f"q{d} desired", f"q{d} MP +2σ", f"q{d} MP −2σ"],
                                                     colors=[light[d], light[d], light[d]],
                                                     widths=[1.5, 0.5, 0.5]), static=True)
                values = np.stack([desired[:, d], centre[:, d] + band, centre[:, d] - band], axis=1)
            rec.send_columns(f"{base}/mp", indexes=idx_ctrl, columns=rr.Scalars.columns(scalars=values))
            if kind == "vel":
                _log_replanning(rec, base, record, k, actual[:, d], d)
                _log_change(rec, base, record, k, actual[:, d], d)


def _log_replanning(rec, base: str, record: EpisodeRecord, k: int, actual, d: int) -> None:
    """Marks on a velocity panel where a re-planned episode's plans start (its ``replan_step`` after 0)."""
    steps = record.get("replan_step", k)
    if steps is None or np.size(steps) < 2:
        return
    steps = np.asarray(steps).reshape(-1)[1:].astype(np.int64)
    rec.log(f"{base}/replan", rr.SeriesPoints(names=[f"q{d} replanning point"], colors=[[220, 30, 30]],
                                              markers=["cross"], marker_sizes=[5.0]), static=True)
    idx = [rr.TimeColumn("iteration", sequence=np.full(steps.size, record.iteration)),
           rr.TimeColumn("sim_time", duration=steps * record.dt)]
    rec.send_columns(f"{base}/replan", indexes=idx, columns=rr.Scalars.columns(scalars=actual[steps]))


def _log_change(rec, base: str, record: EpisodeRecord, k: int, actual, d: int) -> None:
    """Marks on a velocity panel the state at which the box's physics changed (``change_time``,
    tasks.box_pushing.change): whether the motion, or a re-plan, reacts to it."""
    when = record.get("change_time", k)
    if when is None or np.size(when) != 1:
        return
    step = int(round(float(np.ravel(when)[0]) / record.dt))
    if not 0 <= step < actual.shape[0]:
        return
    factor = record.get("change_factor", k)
    label = f"q{d} physics change" + ("" if factor is None else f" (x{float(np.ravel(factor)[0]):.2f})")
    rec.log(f"{base}/change", rr.SeriesPoints(names=[label], colors=[[250, 160, 0]], markers=["diamond"],
                                              marker_sizes=[6.0]), static=True)
    idx = [rr.TimeColumn("iteration", sequence=[record.iteration]), rr.TimeColumn("sim_time", duration=[step * record.dt])]
    rec.send_columns(f"{base}/change", indexes=idx, columns=rr.Scalars.columns(scalars=actual[step:step + 1]))


def _vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit normals ``[V, 3]``: the area-weighted sum of each vertex's face normals (rerun shades a mesh
    by its vertex normals; MuJoCo's own normals belong to the full meshes, not the coarsened ones)."""
    corners = vertices[faces]
    face_normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])  # length: 2 x area
    normals = np.zeros_like(vertices)
    for c in range(3):
        np.add.at(normals, faces[:, c], face_normals)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)


def _shape(geom: dict, color: list[int]):
    kind, size = geom["type"], geom["size"]
    label = [geom["name"]]
    if kind == "mesh":
        vertices, faces = np.asarray(geom["vertices"], dtype=np.float64), np.asarray(geom["faces"], dtype=np.int64)
        return rr.Mesh3D(vertex_positions=vertices.astype(np.float32), triangle_indices=faces.astype(np.uint32),
                         vertex_normals=_vertex_normals(vertices, faces).astype(np.float32), albedo_factor=color)
    if kind == "box":
        return rr.Boxes3D(half_sizes=[size], colors=[color], fill_mode="solid", labels=label, show_labels=False)
    if kind == "capsule":  # MuJoCo: radius, half-length along z, centred; rerun: one end at the origin
        return rr.Capsules3D(lengths=[2 * size[1]], radii=[size[0]], translations=[[0.0, 0.0, -size[1]]],
                             colors=[color], labels=label, show_labels=False)
    if kind == "cylinder":
        return rr.Cylinders3D(lengths=[2 * size[1]], radii=[size[0]], colors=[color], fill_mode="solid",
                              labels=label, show_labels=False)
    half = [size[0]] * 3 if kind == "sphere" else size
    return rr.Ellipsoids3D(half_sizes=[half], colors=[color], fill_mode="solid", labels=label, show_labels=False)


def _log_scene(rec, root: str, record: EpisodeRecord, k: int, scene: Scene, idx_state) -> None:
    body_pos, body_quat = record.get("body_pos", k), record.get("body_quat", k)
    names = list(scene.body_names)
    frames: dict[str, str] = {}
    if body_pos is not None:
        if len(names) < body_pos.shape[1]:
            names += [f"body_{b}" for b in range(len(names), body_pos.shape[1])]
        quat = None if body_quat is None else quat_wxyz_to_xyzw(body_quat.astype(np.float64))
        for b in range(body_pos.shape[1]):
            path = f"{root}/{_part(names[b])}"
            frames[names[b]] = path
            cols = {"translation": body_pos[:, b].astype(np.float64)}
            if quat is not None:
                cols["quaternion"] = quat[:, b]
            rec.send_columns(path, indexes=idx_state, columns=rr.Transform3D.columns(**cols))
    render = scene.render
    for name, entry in render["frames"].items():  # the task's moving frames that are not bodies
        pos, quat = record.get(entry["position"], k), record.get(entry["orientation"] or "", k)
        if pos is None or name in frames:
            continue
        frames[name] = f"{root}/{_part(name)}"
        cols = {"translation": pos.astype(np.float64)}
        if quat is not None:
            cols["quaternion"] = quat_wxyz_to_xyzw(quat.astype(np.float64))
        rec.send_columns(frames[name], indexes=idx_state, columns=rr.Transform3D.columns(**cols))
    targets = {}
    for name, entry in render["targets"].items():  # fixed frames of the episode (a goal)
        pos, quat = record.get(entry["position"], k), record.get(entry["orientation"] or "", k)
        if pos is None or name in frames:
            continue
        frames[name] = targets[name] = f"{root}/{_part(name)}"
        q = [0.0, 0.0, 0.0, 1.0] if quat is None else quat_wxyz_to_xyzw(quat.astype(np.float64)).tolist()
        rec.log(frames[name], rr.Transform3D(translation=pos.astype(np.float64).tolist(),
                                             quaternion=rr.Quaternion(xyzw=q)), static=True)

    with_geoms = set()
    for geom in scene.geoms:
        parent = frames.get(geom["body"], root)  # a body or a declared frame, else the world
        with_geoms.add(geom["body"])
        path = f"{parent}/{_part(geom['name'])}"
        rec.log(path, rr.Transform3D(translation=geom["pos"], quaternion=rr.Quaternion(
            xyzw=quat_wxyz_to_xyzw(np.asarray(geom["quat"], dtype=np.float64)).tolist())),
            _shape(geom, _rgba(geom["rgba"])), static=True)
    for name, path in targets.items():
        if name in with_geoms:
            continue
        half = render["targets"][name]["marker"] or [0.05, 0.05, 0.05]
        rec.log(f"{path}/marker", rr.Boxes3D(half_sizes=[half], colors=[[40, 200, 80, 255]],
                                             fill_mode="MajorWireframe", radii=[0.003], labels=[name],
                                             show_labels=False),
                rr.TransformAxes3D(0.1), static=True)

    for name, key in render["paths"].items():  # the whole path, and the point moving along it
        path = record.get(key, k)
        if path is None:
            continue
        path = path.astype(np.float32)
        rec.log(f"{root}/{_part(name)}_path", rr.LineStrips3D([path], colors=[[255, 140, 0]], radii=[0.002]),
                static=True)
        rec.log(f"{root}/{_part(name)}", rr.Points3D.from_fields(colors=[[255, 90, 0]], radii=[0.008]), static=True)
        rec.send_columns(f"{root}/{_part(name)}", indexes=idx_state, columns=rr.Points3D.columns(positions=path))
    for name, key in render["points"].items():
        points = record.get(key, k)
        if points is not None:
            rec.log(f"{root}/{_part(name)}", rr.Points3D(points.reshape(-1, 3).astype(np.float32),
                                                         colors=[[40, 200, 80]], radii=[0.015]), static=True)


# ------------------------------------------------------------------------------------------ logger
class RerunLogger(RolloutLogger):
    """Log rollouts and training scalars to a rerun recording: one ``.rrd`` per run, optionally live.

    Implements TorchRL's ``Logger`` (``log_scalar``, ``log_hparams``, ``log_histogram``, ``log_video``) and
    :meth:`log_episodes`; see the module docstring for the entity layout and timelines.

    Args:
        run_dir (str or Path): run directory; the recording is ``run_dir/rollouts.rrd``.
        log_every (int): log episodes every ``log_every`` iterations. Default 10.
        num_episodes (int): episodes logged per logged iteration. Default 4.
        spawn (bool): also start a rerun viewer listening on ``bind`` and stream to it; where no window can
            open (Linux without ``DISPLAY`` / ``WAYLAND_DISPLAY``), rerun's gRPC server alone, which keeps the
            stream for a viewer that connects later (``rerun --connect``). The process outlives the logger.
            Default False.
        bind (str): address the spawned viewer listens on: ``127.0.0.1`` (default) reaches it from this
            machine only; any other address (``0.0.0.0``: every interface) exposes its port to the network,
            without authentication.
        stream (str or bool, optional): also stream to a running viewer at this gRPC URL (``True``:
            ``rerun+http://127.0.0.1:9876/proxy``).
        save (bool): write the ``.rrd`` file. Default True.
        dt (float, optional): control step (s), ``env.dt``.
        episode_spacing (float): y offset (m) between the logged episodes in the 3D view. Default 1.0.
        follow_latest (bool): re-send the default blueprint for each newly logged iteration, so the viewer
            shows the latest one (about 0.4 MB per logged iteration with 4 episodes and 7 joints). Default True.
        application_id (str): rerun application id. Default ``"erl"``.
        recording_id (str, optional): rerun recording id; default a fresh UUID.
        exp_name (str), filename (str, optional): see :class:`~erl.logging.base.RolloutLogger`.

    Examples:
        >>> logger = RerunLogger("runs/demo", log_every=10, num_episodes=4, dt=env.dt)  # doctest: +SKIP
        >>> logger.log_episodes(it, out, geoms=env.render_geoms(), body_names=env.body_names,
        ...                     pos_std=dist_pos_std, vel_std=dist_vel_std)  # doctest: +SKIP
        >>> logger.log_scalar("train/success_rate", 0.5, step=it)  # doctest: +SKIP
        >>> logger.close()  # doctest: +SKIP
    """

    suffix = ".rrd"
    _fatal_errors = False  # rerun writes from its own threads; a failed flush (viewer gone) is not fatal
    #: below this many free bytes a file that did not grow at a flush counts as a failed file sink
    FULL_DISK_BYTES = 1 << 20

    def __init__(
        self,
        run_dir: str | Path,
        log_every: int = RolloutLogger.LOG_EVERY,
        num_episodes: int = RolloutLogger.NUM_EPISODES,
        spawn: bool = False,
        stream: str | bool | None = None,
        *,
        bind: str = DEFAULT_BIND,
        save: bool = True,
        dt: float | None = None,
        episode_spacing: float = 1.0,
        follow_latest: bool = True,
        application_id: str = "erl",
        recording_id: str | None = None,
        flush_timeout: float = 10.0,
        exp_name: str = "erl",
        filename: str | None = None,
    ) -> None:
        self.spawn = bool(spawn)
        self.bind = check_bind(bind, "logger.rerun.bind")
        #: the spawned ``rerun`` process (``spawn=True``), else None
        self.viewer: subprocess.Popen | None = None
        self.stream = DEFAULT_URL if stream is True else (stream or None)
        self.save = bool(save)
        self.episode_spacing = float(episode_spacing)
        self.follow_latest = bool(follow_latest)
        self.application_id = application_id
        self.recording_id = recording_id or str(uuid.uuid4())
        self.flush_timeout = float(flush_timeout)
        self._curve_names: set[str] = set()
        self._pending = False  # records logged since the last flush
        self._flushed_size = 0  # the .rrd's size after it
        if not (self.save or self.spawn or self.stream):
            raise ValueError("RerunLogger needs somewhere to write: save=True, spawn=True or stream=URL")
        super().__init__(run_dir, log_every, num_episodes, dt=dt, exp_name=exp_name, filename=filename)

    @property
    def recording(self) -> rr.RecordingStream:
        """The ``rerun.RecordingStream`` this logger writes to."""
        return self.experiment

    # ------------------------------------------------------------------ sink
    def _open(self) -> rr.RecordingStream:
        rec = rr.RecordingStream(self.application_id, recording_id=self.recording_id)
        sinks = []
        if self.save:
            sinks.append(rr.FileSink(str(self.path)))
        if self.spawn:
            port = DEFAULT_PORT if self.stream is None else _port_of(self.stream)
            serve_only = not has_display()
            try:
                self.viewer = spawn_viewer(bind=self.bind, port=port, serve_only=serve_only, wait=30.0)
            except (OSError, RuntimeError) as exc:  # no rerun binary, port taken, ...
                raise RuntimeError(f"cannot spawn the rerun viewer on {self.bind}:{port}: {exc}") from exc
            if serve_only:
                log.warning("no display: started rerun's gRPC server on %s:%d instead of a viewer; open it with "
                            "`rerun --connect %s` (from another machine through an SSH tunnel)",
                            self.bind, port, grpc_url(self.bind, port))
            if self.stream is None:
                sinks.append(rr.GrpcSink(grpc_url(self.bind, port)))
        if self.stream is not None:
            sinks.append(rr.GrpcSink(self.stream))
        blueprint = make_blueprint()
        if sinks:
            rec.set_sinks(*sinks, default_blueprint=blueprint)
        rec.send_blueprint(blueprint, make_active=True, make_default=True)
        return rec

    def _flush(self) -> None:
        pending, self._pending = self._pending, False
        try:
            self.recording.flush(timeout_sec=self.flush_timeout)
        except Exception as exc:
            if pending and self._file_sink_stalled():
                raise FileSinkStalled(f"rerun's file writer stopped ({exc})") from exc
            raise
        if pending and self._file_sink_stalled():
            raise FileSinkStalled("the flush wrote nothing of the records logged since the last one")

    def _file_sink_stalled(self) -> bool:
        """Whether the ``.rrd`` did not grow at a flush of new records on a disk with (almost) no space
        left. rerun's file writer runs in its own thread and, on a write error, stops with a message
        in its own log, while logging calls go on succeeding and only some flushes raise: without
        this check the rest of a run would be logged into nothing until :meth:`close`."""
        if not self.save:
            return False
        try:
            size = self.path.stat().st_size
        except OSError:
            size = 0
        grew, self._flushed_size = size > self._flushed_size, max(size, self._flushed_size)
        return not grew and shutil.disk_usage(self.path.parent).free < self.FULL_DISK_BYTES

    def _is_fatal(self, exc: BaseException) -> bool:
        return isinstance(exc, FileSinkStalled)

    def _close(self) -> None:
        try:
            self.recording.flush(timeout_sec=self.flush_timeout)
        finally:
            self.recording.disconnect()  # writes the .rrd footer

    # ------------------------------------------------------------------ scalars & co
    def _write_scalar(self, name: str, value: float, iteration: int) -> None:
        rec = self.recording
        path = _tag_path("/curves", name)
        if path not in self._curve_names:
            self._curve_names.add(path)
            rec.log(path, rr.SeriesLines(names=[name]), static=True)
        rec.reset_time()
        rec.set_time("iteration", sequence=iteration)
        rec.log(path, rr.Scalars(value))
        self._pending = True

    def _write_hparams(self, cfg: dict) -> None:
        lines = ["# hyper-parameters", "", "| key | value |", "|---|---|"]
        lines += [f"| {k} | {v} |" for k, v in sorted(_flatten(cfg).items())]
        self.recording.log("/hparams", rr.TextDocument("\n".join(lines), media_type="text/markdown"), static=True)

    def _write_histogram(self, name: str, values: np.ndarray, bins: int, iteration: int) -> None:
        values = values[np.isfinite(values)]
        counts, edges = np.histogram(values, bins=bins) if values.size else (np.zeros(1), np.zeros(2))
        rec = self.recording
        rec.reset_time()
        rec.set_time("iteration", sequence=iteration)
        rec.log(_tag_path("/histograms", name), rr.BarChart(counts.astype(np.float64),
                                                            abscissa=0.5 * (edges[1:] + edges[:-1])))

    def _write_video(self, name: str, video: torch.Tensor, iteration: int) -> None:
        v = torch.as_tensor(video).detach().cpu()
        if v.dim() == 5:
            v = v[0]
        if v.dim() != 4 or v.shape[1] not in (1, 3, 4):
            raise ValueError(f"video must be [T, C, H, W] or [N, T, C, H, W] with C in (1, 3, 4), got {tuple(v.shape)}")
        if v.is_floating_point():
            v = (v.clamp(0, 1) * 255).round()
        frames = v.to(torch.uint8).permute(0, 2, 3, 1).numpy()
        rec, path = self.recording, _tag_path("/media", name)
        for f, frame in enumerate(frames):
            rec.reset_time()
            rec.set_time("iteration", sequence=iteration)
            rec.set_time("frame", sequence=f)
            rec.log(path, rr.Image(frame[..., 0] if frame.shape[-1] == 1 else frame))
        rec.reset_time()

    # ------------------------------------------------------------------ episodes
    def _write_episodes(self, record: EpisodeRecord, scene: Scene) -> None:
        log_record(self.recording, record, scene, episode_spacing=self.episode_spacing)
        self._pending = True
        if self.follow_latest:
            self.recording.send_blueprint(make_blueprint(record.iteration, record.num_episodes, record.num_dof),
                                          make_active=True, make_default=True)


class FileSinkStalled(RuntimeError):
    """rerun's file sink wrote nothing at a flush that had records to write, on a disk with almost no
    space left: its writer thread failed (rerun reports that only in its own log)."""


def _port_of(url: str) -> int:
    try:
        return int(url.rsplit(":", 1)[1].split("/", 1)[0])
    except (IndexError, ValueError):
        return DEFAULT_PORT


def _flatten(cfg: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(cfg, dict):
        out = {}
        for k, v in cfg.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix.rstrip("."): cfg}
