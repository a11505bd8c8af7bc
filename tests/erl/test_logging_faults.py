"""Faults around erl's log files: a .rrd cut anywhere (its footer included), a full disk while
logging, and erl.replay on a bad selection or a file that is not a log at all."""

from __future__ import annotations

import errno
import re
import struct
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from rerun.chunk import RrdReader

from episode_fixtures import SYNTHETIC_RENDER, synthetic_episodes
from erl.logging import LogFileError, LoggingFailedWarning, LogTruncatedWarning, McapLogger, RerunLogger, read_mcap, read_rrd
from erl.replay import main as replay_main

N, T, D, B = 2, 12, 3, 4
DT = 0.02
ITERATIONS = (0, 1, 2)


def _log(logger) -> None:
    episodes, body_names, geoms = synthetic_episodes(N, T, D, B, seed=7)
    for it in ITERATIONS:
        td = episodes.clone()
        td["pos"] = td["pos"] + it
        assert logger.log_episodes(it, td, geoms=geoms, body_names=body_names, render=SYNTHETIC_RENDER)
        assert logger.log_scalar("train/success_rate", 0.25 * it, step=it)


@pytest.fixture(scope="module")
def rrd_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("rrd_run")
    logger = RerunLogger(run_dir, log_every=1, num_episodes=N, dt=DT, follow_latest=False)
    _log(logger)
    logger.close()
    return logger.path


def _rerun_chunks(path: Path) -> list | None:
    """The recording's chunks as rerun reads them (None: no recording in the file yet)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # rerun's "no footer" note on a footer-less prefix
        reader = RrdReader(str(path))
        recordings = reader.recordings()
        return list(reader.stream(store=recordings[0]).to_chunks()) if recordings else None


def _messages(data: bytes) -> tuple[list[int], int]:
    """(ends of the messages before the end-of-stream message, offset of that message), walking the
    16-byte message headers (kind u64, length u64) after the 12-byte stream header."""
    ends, off = [], 12
    while True:
        kind, length = struct.unpack_from("<QQ", data, off)
        if kind == 0:
            return ends, off
        off += 16 + length
        ends.append(off)


def test_a_cut_anywhere_keeps_every_complete_chunk(rrd_run, tmp_path):
    data = rrd_run.read_bytes()
    ends, eos = _messages(data)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        manifest = len(RrdReader(str(rrd_run)).store())  # the chunk count rerun's own footer records
    full = _rerun_chunks(rrd_run)
    assert len(full) == manifest > 50
    assert len(data) - eos > 0.2 * len(data)  # the footer rerun writes at close is a large part of the file

    # the number of complete chunks in each message prefix, counted by rerun on exactly those bytes
    reference = {}
    for b in sorted({ends[i] for i in np.linspace(0, len(ends) - 1, 9).astype(int)}):
        part = tmp_path / "part.rrd"
        part.write_bytes(data[:b])
        chunks = _rerun_chunks(part)
        if chunks:  # the first messages describe the stores and carry no chunk
            reference[b] = [c.id for c in chunks]
    picks = sorted(reference)
    footer_len = len(data) - eos
    cuts = {b + d: b for b in picks[:-1] for d in (1, 9, 17)}  # inside the next message
    cuts.update({eos + d: eos for d in (0, 5, 16, 17, footer_len // 3, footer_len // 2, footer_len - 40,
                                        footer_len - 32, footer_len - 20, footer_len - 1)})  # inside the footer
    reference[eos] = [c.id for c in full]
    for cut, before in sorted(cuts.items()):
        path = tmp_path / f"cut_{cut}.rrd"
        path.write_bytes(data[:cut])
        with pytest.warns(LogTruncatedWarning) as record:
            got = read_rrd(path)
        message = " ".join(str(w.message) for w in record)
        assert str(path) in message and "truncated" in message, message
        assert [c.id for c in got.chunks] == reference[before], cut
    assert len(reference[eos]) == manifest


def test_a_complete_file_reads_without_warning(rrd_run):
    with warnings.catch_warnings():
        warnings.simplefilter("error", LogTruncatedWarning)
        assert len(read_rrd(rrd_run).chunks) == len(_rerun_chunks(rrd_run))


# ------------------------------------------------------------------------------------------ erl.replay
@pytest.fixture(scope="module")
def mcap_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("mcap_run")
    with McapLogger(run_dir, log_every=1, num_episodes=N, dt=DT) as logger:
        _log(logger)
    return logger.path


@pytest.mark.parametrize("kind", ["mcap", "rrd"])
@pytest.mark.parametrize("iteration", [-99, 7, -4])
def test_replay_of_a_missing_iteration_names_it_and_the_logged_ones(kind, iteration, mcap_run, rrd_run, tmp_path,
                                                                    capsys):
    path = mcap_run if kind == "mcap" else rrd_run
    assert replay_main([str(path), "--iteration", str(iteration), "--out", str(tmp_path / "x.rrd")]) == 1
    err = capsys.readouterr().err
    assert f"--iteration {iteration} " in err and str(path) in err, err
    assert str(list(ITERATIONS)) in err, err  # the iterations the file holds
    assert not (tmp_path / "x.rrd").exists()
    assert replay_main([str(path), "--iteration", str(-len(ITERATIONS)), "--out", str(tmp_path / "y.rrd")]) == 0


def _corrupt_files(rrd_run: Path, mcap_run: Path) -> dict[str, bytes]:
    rng = np.random.default_rng(11)
    rrd_head = rrd_run.read_bytes()[:12]
    return {
        "empty.rrd": b"",
        "empty.mcap": b"",
        "random.rrd": rng.bytes(4096),
        "random.mcap": rng.bytes(4096),
        "text.rrd": b"iteration,return\n0,1.0\n",
        "magic_then_noise.rrd": rrd_head + rng.bytes(4096),
        "framed_noise.rrd": rrd_head + struct.pack("<QQ", 2, 256) + rng.bytes(256),  # a frame, garbage inside
        "magic_then_noise.mcap": mcap_run.read_bytes()[:8] + rng.bytes(4096),
    }


def test_replay_of_a_corrupt_file_names_it(rrd_run, mcap_run, tmp_path, capsys):
    for file, data in _corrupt_files(rrd_run, mcap_run).items():
        path = tmp_path / file
        path.write_bytes(data)
        assert replay_main([str(path), "--out", str(tmp_path / "x.rrd")]) == 2, file
        err = capsys.readouterr().err
        assert err.startswith("erl-replay: error: ") and str(path) in err, (file, err)
        assert "Traceback" not in err


# ------------------------------------------------------------------------------------------ full disk
class _FullDisk:
    """A file that takes ``room`` more bytes, writes what fits of the next write, then fails with
    ENOSPC, as a filling disk does; truncating gives the cut bytes' room back."""

    def __init__(self, raw, room: int):
        self.raw, self.room = raw, room

    def write(self, data) -> int:
        if self.room <= 0:
            raise OSError(errno.ENOSPC, "No space left on device")
        n = min(len(data), self.room)
        self.raw.write(bytes(memoryview(data)[:n]))
        self.room -= n
        return n

    def truncate(self, size: int) -> int:
        self.room += self.raw.seek(0, 2) - size
        return self.raw.truncate(size)

    def __getattr__(self, name):
        return getattr(self.raw, name)


def _record_writes(run_dir, episodes, td, body_names, geoms) -> list[int]:
    """The sizes of the writes that logging ``td`` after ``episodes`` makes (whole records each)."""
    logger = McapLogger(run_dir, log_every=1, num_episodes=N, dt=DT, chunk_size=4096)
    logger.log_episodes(0, episodes, geoms=geoms, body_names=body_names, render=SYNTHETIC_RENDER)
    sizes, file = [], logger.experiment.file
    write = file.write
    file.write = lambda data: sizes.append(memoryview(data).nbytes) or write(data)
    logger.log_episodes(1, td)
    logged = list(sizes)
    logger.close()
    return logged


@pytest.mark.parametrize("inside", [True, False])  # the disk fills inside a record / exactly at a record's end
def test_a_full_disk_names_the_file_and_keeps_it_readable(inside, tmp_path):
    import mcap.reader

    episodes, body_names, geoms = synthetic_episodes(N, T, D, B, seed=7)
    td = episodes.clone()
    td["pos"] = td["pos"] + 1
    room = 0
    if inside:  # halfway into the second batch's largest record before its last chunk (which holds the
        # batch's summary) and that chunk's index: its freed part holds the footer
        sizes = _record_writes(tmp_path / "dry", episodes, td, body_names, geoms)
        big = max(range(len(sizes) - 3), key=sizes.__getitem__)  # a flush writes [pending, chunk, index]
        assert sizes[big] > 200
        room = sum(sizes[:big]) + sizes[big] // 2
    run_dir = tmp_path / "run"
    logger = McapLogger(run_dir, log_every=1, num_episodes=N, dt=DT, chunk_size=4096)
    assert logger.log_episodes(0, episodes, geoms=geoms, body_names=body_names, render=SYNTHETIC_RENDER)
    written = logger.path.stat().st_size
    logger.experiment.file.raw = _FullDisk(logger.experiment.file.raw, room)
    with pytest.warns(LoggingFailedWarning) as record:
        assert logger.log_episodes(1, td) is False
    message = str(record[0].message)
    assert str(logger.path) in message and "the disk is full" in message, message
    assert logger.log_scalar("train/success_rate", 1.0, step=1) is False  # stops writing, never raises
    logger.close()
    assert sorted(p.name for p in run_dir.iterdir()) == [logger.path.name]  # no partial or temporary file left
    size = logger.path.stat().st_size
    assert size >= written

    if room:  # the partial record is cut off and the file ends with a footer: any MCAP reader reads it
        with open(logger.path, "rb") as f:
            n = sum(1 for _ in mcap.reader.make_reader(f).iter_messages())
        assert n > 0
        with warnings.catch_warnings():
            warnings.simplefilter("error", LogTruncatedWarning)
            run = read_mcap(logger.path)
    else:  # no room for a footer: the file ends at its last complete record
        assert size == written
        with pytest.warns(LogTruncatedWarning, match="truncated"):
            run = read_mcap(logger.path)
    assert run.iteration_indices == [0]  # iteration 1 was never complete
    got = run.iterations()[0].data
    assert set(got.keys(True, True)) == set(episodes.keys(True, True))
    for key in episodes.keys(True, True):
        torch.testing.assert_close(got[key], episodes[key], rtol=0, atol=0, equal_nan=True)
