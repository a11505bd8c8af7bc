"""Replay logged episodes in the rerun viewer, or write them to a new ``.rrd``.

Usage::

    python -m erl.replay RUN_DIR_OR_FILE [--iteration I] [--episode K] [--out replay.rrd] [--list]
    erl-replay runs/demo --iteration -1 --episode 0          # the last logged iteration, episode 0, in the viewer
    erl-replay runs/demo/rollouts.mcap --out ep.rrd           # no display needed

Input: a run directory (its ``.mcap`` is preferred: it holds the full episodes; else its ``.rrd``), an
``.mcap`` written by :class:`erl.logging.McapLogger` (episodes are re-logged with the layout of
:mod:`erl.logging.rerun_logger`) or an ``.rrd`` written by :class:`erl.logging.RerunLogger` (the selected
entities are copied). Training curves are always included. Without ``--out`` a viewer is spawned.

A spawned viewer listens on 127.0.0.1 only unless ``--bind`` says otherwise; it opens the replay as a
finished file. On a machine without a display, asking for a viewer fails at once and suggests ``--out``.

Exit codes: 0 ok, 1 nothing matches the selection, 2 unreadable input (:class:`erl.logging.LogFileError`)
or no display for the viewer.
"""

from __future__ import annotations

import argparse
import re
import sys
import tempfile
import uuid
from pathlib import Path
from typing import Sequence

from erl.logging.viewer import DEFAULT_BIND, has_display, spawn_viewer

__all__ = ["main", "replay", "has_display", "NoDisplayError", "DEFAULT_BIND"]


def _input_file(path: Path) -> Path:
    from erl.logging.reader import LogFileError

    if not path.exists():
        raise LogFileError(f"{path}: no such file or directory")
    if path.is_dir():
        for suffix in (".mcap", ".rrd"):
            files = sorted(path.glob(f"*{suffix}"), key=lambda p: (len(p.stem), p.stem))
            if files:
                return files[0] if suffix == ".rrd" or len(files) == 1 else path
        raise LogFileError(f"{path}: run directory contains no .mcap or .rrd file")
    if path.suffix not in (".mcap", ".rrd"):
        raise LogFileError(f"{path}: expected an .mcap or .rrd file (got suffix {path.suffix!r})")
    return path


class NoDisplayError(RuntimeError):
    """A viewer was asked for on a machine without a display."""


def _check_display() -> None:
    if not has_display():
        raise NoDisplayError(
            "no display here (DISPLAY and WAYLAND_DISPLAY are unset), so no viewer can open; write the episodes "
            "to a file with --out replay.rrd and open it on a machine with a display (rerun replay.rrd)"
        )


def _open_recording(out: Path, application_id: str):
    """A recording that writes ``out``; a viewer, if any, opens that file when it is complete
    (:func:`erl.logging.viewer.spawn_viewer`), so nothing waits on a network connection."""
    import rerun as rr

    rec = rr.RecordingStream(application_id, recording_id=str(uuid.uuid4()))
    out.parent.mkdir(parents=True, exist_ok=True)
    rec.set_sinks(rr.FileSink(str(out)))
    return rec


def _close(rec) -> None:
    rec.flush(timeout_sec=30.0)
    rec.disconnect()


def _iteration_logged(iteration: int | None, logged: list[int], path: Path) -> bool:
    """Whether ``--iteration`` names a logged iteration (negative: counted from the last); if not,
    say so with the iterations the file holds."""
    if iteration is None or (iteration in logged if iteration >= 0 else -len(logged) <= iteration):
        return True
    if not logged:
        print(f"erl-replay: --iteration {iteration}: {path} holds no logged episodes", file=sys.stderr)
    else:
        print(f"erl-replay: --iteration {iteration} is not logged in {path}; logged iterations: {logged} "
              f"(or -1 to -{len(logged)}, counted from the last)", file=sys.stderr)
    return False


def _replay_mcap(path: Path, iteration: int | None, episode: int | None, out: Path | None,
                 list_only: bool) -> int:
    import rerun as rr
    import torch

    from erl.logging.episode import make_record
    from erl.logging.reader import read_mcap
    from erl.logging.rerun_logger import log_record, make_blueprint, _tag_path

    run = read_mcap(path)
    if list_only:
        for it in run.iterations():
            print(f"iteration {it.iteration}: episodes {it.episodes} (batch indices {it.batch_indices})")
        print(f"scalars: {', '.join(sorted(run.scalars)) or '-'}")
        return 0
    if not _iteration_logged(iteration, run.iteration_indices, path):
        return 1
    selected = run.select(iteration, episode)
    if not selected:
        print(f"erl-replay: no logged episode matches --iteration {iteration} --episode {episode} in {path}; "
              f"logged iterations: {run.iteration_indices}", file=sys.stderr)
        return 1
    rec = _open_recording(out, "erl-replay")
    groups: dict[int, list] = {}
    for ep in selected:
        groups.setdefault(ep.iteration, []).append(ep)
    for it, eps in sorted(groups.items()):
        eps.sort(key=lambda e: e.episode)
        data = torch.stack([e.data for e in eps])
        record = make_record(it, data, num_episodes=len(eps), dt=eps[0].dt)
        record.batch_indices = [e.batch_index for e in eps]
        log_record(rec, record, eps[0].scene, slots=[e.episode for e in eps])
    for name, (steps, values) in run.scalars.items():
        entity = _tag_path("/curves", name)
        rec.log(entity, rr.SeriesLines(names=[name]), static=True)
        rec.send_columns(entity, indexes=[rr.TimeColumn("iteration", sequence=steps)],
                         columns=rr.Scalars.columns(scalars=values))
    last_it = max(groups)
    last = groups[last_it]
    rec.send_blueprint(make_blueprint(last_it, [e.episode for e in last], int(last[0].data["pos"].shape[-1])),
                       make_active=True, make_default=True)
    _close(rec)
    print(f"replayed {len(selected)} episode(s) of iteration(s) {sorted(groups)} from {path} to {out}")
    return 0


_ITER = re.compile(r"^/rollouts/iter_(\d+)(?:/ep_(\d+))?")


def _replay_rrd(path: Path, iteration: int | None, episode: int | None, out: Path | None,
                list_only: bool) -> int:
    from erl.logging.reader import read_rrd
    from erl.logging.rerun_logger import make_blueprint

    recording = read_rrd(path)
    found: dict[int, set[int]] = {}
    for entity in recording.entity_paths:
        m = _ITER.match(entity)
        if m:
            slots = found.setdefault(int(m.group(1)), set())
            if m.group(2) is not None:
                slots.add(int(m.group(2)))
    if list_only:
        for it in sorted(found):
            print(f"iteration {it}: episodes {sorted(found[it])}")
        return 0
    iterations = sorted(found)
    if not _iteration_logged(iteration, iterations, path):
        return 1
    if iteration is not None:
        wanted = iterations[iteration] if iteration < 0 else iteration
        iterations = [i for i in iterations if i == wanted]
    if episode is not None:
        iterations = [i for i in iterations if episode in found[i]]
    if not iterations:
        print(f"erl-replay: no logged episode matches --iteration {iteration} --episode {episode} in {path}; "
              f"logged iterations: {sorted(found)}", file=sys.stderr)
        return 1

    def keep(entity: str) -> bool:
        m = _ITER.match(entity)
        if m is None:
            if entity.startswith("/curves/logged_episodes/ep_") and episode is not None:
                return entity.startswith(f"/curves/logged_episodes/ep_{episode}/") or \
                    entity == f"/curves/logged_episodes/ep_{episode}"
            return True
        if int(m.group(1)) not in iterations:
            return False
        return episode is None or m.group(2) is None or int(m.group(2)) == episode

    chunks = [c for c in recording.chunks if keep(c.entity_path) and c.entity_path != "/__properties"]
    rec = _open_recording(out, recording.application_id or "erl-replay")
    rec.send_chunks(chunks)
    last = iterations[-1]
    slots = sorted(found[last]) if episode is None else [episode]
    num_dof = len({e.split("/")[6] for e in recording.entity_paths
                   if e.startswith(f"/rollouts/iter_{last:06d}/ep_{slots[0]}/joints/pos/q")})
    rec.send_blueprint(make_blueprint(last, slots, num_dof), make_active=True, make_default=True)
    _close(rec)
    n = sum(len(found[i]) if episode is None else 1 for i in iterations)
    print(f"replayed {n} episode(s) of iteration(s) {iterations} from {path} to {out}")
    return 0


def replay(path: str | Path, iteration: int | None = None, episode: int | None = None,
           out: str | Path | None = None, spawn: bool | None = None, list_only: bool = False,
           bind: str = DEFAULT_BIND, port: int = 9876) -> int:
    """Replay logged episodes; returns the exit code (see the module docstring).

    Args:
        path: run directory, ``.mcap`` or ``.rrd``.
        iteration (int, optional): logged iteration to replay (negative: from the last); default all.
        episode (int, optional): logged-episode slot; default all.
        out (path, optional): write a new ``.rrd`` there.
        spawn (bool, optional): open a viewer; default: when ``out`` is not given.
        list_only (bool): print the logged iterations and episodes and stop.
        bind: address the spawned viewer listens on (default this machine only; ``0.0.0.0`` for all).
        port: the spawned viewer's port.

    Raises:
        LogFileError: unreadable input.
        NoDisplayError: a viewer was asked for on a machine without a display (raised before any work).
    """
    file = _input_file(Path(path))
    out = None if out is None else Path(out)
    spawn = (out is None if spawn is None else spawn) and not list_only
    if spawn:
        _check_display()
        if out is None:  # the viewer opens a finished file: no flush over a socket to wait on
            out = Path(tempfile.mkdtemp(prefix="erl-replay-")) / f"{file.stem or 'replay'}.rrd"
    if out is not None and file.is_file() and out.resolve() == file.resolve():
        from erl.logging.reader import LogFileError

        raise LogFileError(f"{out}: --out would overwrite the input")
    is_mcap = file.is_dir() or file.suffix == ".mcap"
    fn = _replay_mcap if is_mcap else _replay_rrd
    code = fn(file, iteration, episode, out, list_only)
    if spawn and code == 0:
        spawn_viewer(out, bind, port)
        print(f"opened {out} in a rerun viewer listening on {bind}:{port}")
    return code


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m erl.replay`` and ``erl-replay``."""
    parser = argparse.ArgumentParser(prog="erl-replay", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("path", help="run directory, .mcap or .rrd file")
    parser.add_argument("--iteration", "-i", type=int, default=None,
                        help="logged iteration to replay (negative counts from the last; default all)")
    parser.add_argument("--episode", "-e", type=int, default=None, help="logged episode slot (default all)")
    parser.add_argument("--out", "-o", type=Path, default=None, help="write a new .rrd instead of opening a viewer")
    parser.add_argument("--spawn", action="store_true", help="also open the viewer when --out is given")
    parser.add_argument("--list", action="store_true", help="list the logged iterations and episodes")
    parser.add_argument("--bind", default=DEFAULT_BIND,
                        help=f"address the viewer listens on (default {DEFAULT_BIND}, this machine only)")
    parser.add_argument("--port", type=int, default=9876, help="the viewer's port")
    args = parser.parse_args(argv)
    from erl.logging.reader import LogFileError

    try:
        return replay(args.path, args.iteration, args.episode, args.out,
                      spawn=True if args.spawn else None, list_only=args.list, bind=args.bind, port=args.port)
    except (LogFileError, NoDisplayError) as exc:
        print(f"erl-replay: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
