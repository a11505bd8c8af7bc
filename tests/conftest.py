"""Test-wide setup: tests/ on sys.path (for the shared modules ``episode_fixtures`` and ``short_runs``),
and the ``count_calls`` fixture."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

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
