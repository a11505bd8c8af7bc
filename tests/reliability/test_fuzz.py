"""Fuzzed MP operations (tests/reliability/fuzz_mp.py): no silent NaN/inf, no raw exception, no
float32 likelihood more than 1 % off float64. ERL_FUZZ_SETS sets the number of sets per MP and
dtype (default 40 here; benchmarks/fuzz_mp.py runs 1,000)."""

import os

import pytest
import torch

from fuzz_mp import KINDS, fuzz

SETS = int(os.environ.get("ERL_FUZZ_SETS", "40"))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["float32", "float64"])
@pytest.mark.parametrize("kind", KINDS)
def test_fuzzed_operations_are_finite_or_named(kind, dtype):
    out = fuzz(kind, dtype, SETS, seed=1)
    assert not out["failures"], "\n".join(out["failures"][:20])
    assert sum(v for k, v in out["counts"].items() if k.endswith(": ok")) > SETS  # most operations do run
