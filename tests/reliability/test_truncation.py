"""Logs cut at random byte offsets (a killed run, a partial copy): an .mcap yields exactly the
episodes of its complete chunks, or a LogFileError naming the file; never a wrong episode.
(The .rrd counterpart is tests/erl/test_logging_rerun_recovery.py.)"""

from __future__ import annotations

import random
import warnings

import pytest
import torch

from erl.logging import LogFileError, McapLogger, read_mcap
from episode_fixtures import SYNTHETIC_RENDER, synthetic_episodes
from erl.logging.reader import LogTruncatedWarning

N, T, D, B = 2, 100, 7, 10
ITERATIONS = 6


@pytest.fixture(scope="module")
def mcap(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("mcap")
    episodes, body_names, geoms = synthetic_episodes(N, T, D, B, seed=1)
    logger = McapLogger(run_dir, log_every=1, num_episodes=N, dt=0.02, chunk_size=8 * 1024)
    logged = {}
    for it in range(ITERATIONS):
        td = episodes.clone()
        td["pos"] = td["pos"] + it
        logger.log_episodes(it, td, geoms=geoms, body_names=body_names, render=SYNTHETIC_RENDER)
        logger.log_scalar("train/return", float(it), step=it)
        logged[it] = td
    logger.close()
    return logger.path, logged


def test_random_cuts_yield_complete_episodes_only(mcap, tmp_path):
    path, logged = mcap
    data = path.read_bytes()
    rng = random.Random(0)
    counts, errors = [], 0
    for cut_at in sorted(rng.randrange(1, len(data)) for _ in range(24)):
        cut = tmp_path / f"cut_{cut_at}.mcap"
        cut.write_bytes(data[:cut_at])
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                run = read_mcap(cut)
            except LogFileError as exc:
                assert str(cut) in str(exc)  # the message names the file
                errors += 1
                counts.append(0)
                continue
        assert any(issubclass(w.category, LogTruncatedWarning) for w in caught), "a cut file must say so"
        assert run.truncated
        for ep in run.episodes:
            expected = logged[ep.iteration][ep.episode]
            assert torch.equal(ep.data["pos"], expected["pos"]), (cut_at, ep.iteration, ep.episode)
            assert torch.equal(ep.data["reward"], expected["reward"])
        counts.append(len(run.episodes))
    assert counts == sorted(counts)  # a longer prefix never yields fewer episodes
    assert counts[-1] > 0 and errors < len(counts)
    full = read_mcap(path)
    assert len(full.episodes) == N * ITERATIONS and not full.truncated
