"""A cut .rrd keeps every complete message: read_rrd recovers the chunks before the cut and
says where it is. The framing erl walks is checked against rerun's own reader."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from erl.logging import LogFileError, read_rrd
from erl.logging.reader import LogTruncatedWarning, rrd_complete_prefix


@pytest.fixture(scope="module")
def rrd(tmp_path_factory):
    path = tmp_path_factory.mktemp("rrd") / "rollouts.rrd"
    rec = rr.RecordingStream("erl", recording_id="recovery-test")
    rec.set_sinks(rr.FileSink(str(path)))
    rng = np.random.default_rng(0)
    for i in range(60):
        rec.set_time("iteration", sequence=i)
        rec.log("curves/train/return", rr.Scalars(float(i)))
        if i % 10 == 0:
            rec.log(f"episodes/{i}", rr.Points3D(rng.random((300, 3))))
        rec.flush()  # one chunk message per iteration, as a training run flushes
    rec.disconnect()
    return path


def _boundaries(data: bytes) -> list[int]:
    """Ends of the complete messages, walking the prefixes erl computes."""
    out = []
    end, _ = rrd_complete_prefix(data)
    while end > 12:
        out.append(end)
        end, _ = rrd_complete_prefix(data[: end - 1])
    return sorted(set(out))


def _chunk_ids(chunks):
    return [c.id for c in chunks]


def test_framing_matches_rerun(rrd):
    data = rrd.read_bytes()
    end, cut = rrd_complete_prefix(data)
    assert cut is None and end < len(data)  # stops at the end-of-stream message; the footer follows
    full = RrdReader(str(rrd))
    n_full = len(list(full.stream(store=full.recordings()[0]).to_chunks()))
    bounds = _boundaries(data)
    assert len(bounds) >= 60
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for b in bounds[:: max(1, len(bounds) // 8)]:  # rerun itself reads every prefix that ends there
            part = rrd.parent / "part.rrd"
            part.write_bytes(data[:b])
            reader = RrdReader(str(part))
            assert len(list(reader.stream(store=reader.recordings()[0]).to_chunks())) <= n_full


def test_any_cut_recovers_every_complete_chunk_and_says_where(rrd):
    data = rrd.read_bytes()
    full = read_rrd(rrd)
    full_ids = _chunk_ids(full.chunks)
    bounds = _boundaries(data)
    counts = []
    for b in bounds[1:-1:3]:
        cut = rrd.parent / "cut.rrd"
        cut.write_bytes(data[: b + 7])  # 7 bytes into the next message
        with pytest.warns(LogTruncatedWarning, match=f"cut inside the message at byte {b:,}"):
            got = read_rrd(cut)
        ids = _chunk_ids(got.chunks)
        assert ids == full_ids[: len(ids)]  # the recording's own chunks, in order
        part = rrd.parent / "part.rrd"
        part.write_bytes(data[:b])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            reader = RrdReader(str(part))  # rerun on the same complete bytes: nothing was lost
            assert len(ids) == len(list(reader.stream(store=reader.recordings()[0]).to_chunks()))
        counts.append(len(ids))
    assert counts == sorted(counts) and counts[-1] > counts[0] and counts[-1] >= 50


def test_a_cut_before_any_complete_message_is_an_error(rrd, tmp_path):
    data = rrd.read_bytes()
    cut = tmp_path / "cut.rrd"
    cut.write_bytes(data[:20])  # inside the first message
    with pytest.raises(LogFileError, match="truncated or corrupted"):
        read_rrd(cut)
