"""Test-wide setup: tests/ on sys.path (for the shared modules ``episode_fixtures`` and ``short_runs``),
one torch thread per test process, and the ``count_calls`` fixture."""

import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

# One torch thread per test process (each xdist worker, each run a test starts, which inherit it):
# erl's num_threads=null takes every core otherwise, and two workers that each spin two OpenMP
# threads on two cores run several times slower than one thread each. Set it before running pytest
# to give each process more.
os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest


@pytest.fixture
def count_calls(monkeypatch):
    """``count_calls(cls, name)``: wrap method ``name`` of ``cls`` for the test; returns the list of
    its calls' arguments (the method still runs) and the original function."""

    def wrap(cls, name):
        original, calls = getattr(cls, name), []

        def counted(self, *args, **kwargs):
            calls.append(args)
            return original(self, *args, **kwargs)

        monkeypatch.setattr(cls, name, counted)
        return calls, original

    return wrap


#: files whose tests share a cache of their own (not a pytest fixture): one worker runs all of them
_SHARED_CACHES = {"test_protocol.py"}


def pytest_collection_modifyitems(config, items):
    """For ``--dist loadgroup`` (pyproject's addopts): the tests of a file that shares a module- or
    class-scoped fixture (a trained run, a Ray cluster) stay on one worker, so the fixture is built
    once; every other test goes to whichever worker is free, the ``long`` ones first, so no long file
    or test holds the suite's end."""
    shared = set()
    for item in items:
        info = getattr(item, "_fixtureinfo", None)
        for defs in (info.name2fixturedefs.values() if info is not None else ()):
            if any(d.scope in ("module", "class", "package") for d in defs):
                shared.add(item.path)
    for item in items:
        if item.path in shared or item.path.name in _SHARED_CACHES:
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::", 1)[0]))
    # the tests marked long first (a stable sort: otherwise in collection order): xdist hands out the
    # groups (largest first) and then single tests in this order, so a long one does not start when
    # the other worker is nearly done and hold the suite's end alone
    items.sort(key=lambda item: item.get_closest_marker("long") is None)
