"""erl/ laid out by role: the old module paths still import, as the same modules, with a warning;
checkpoints that name an old path resume."""

import importlib
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

import erl
from erl.run.checkpoint import config_diff

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("old,new", sorted(erl.MOVED.items()))
def test_old_module_path_is_the_moved_module(old, new):
    module = importlib.import_module(new)
    sys.modules.pop(old, None)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        alias = importlib.import_module(old)
    assert alias is module and alias.__spec__.name == new
    assert any(issubclass(w.category, DeprecationWarning) and f"{old} moved to {new}" in str(w.message) for w in caught)


def test_old_paths_of_submodules_and_objects():
    from erl.algos.projections.kl import KLProjection

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        from erl.projections.kl import KLProjection as Old
        from erl.tce import TCELoss
    assert Old is KLProjection
    assert erl.moved_name("erl.tce.TCELoss") == "erl.algos.tce.TCELoss"
    assert TCELoss is importlib.import_module("erl.algos.tce").TCELoss


def test_fresh_interpreter_imports_an_old_path_once():
    """No second copy of a moved module (the path finder would load erl/algos/tce.py again as erl.tce)."""
    code = ("import warnings; warnings.simplefilter('ignore'); import sys, erl.tce, erl.algos.tce; "
            "assert erl.tce is erl.algos.tce; assert sys.modules['erl.tce'] is sys.modules['erl.algos.tce']; "
            "from erl.projections import kl; import erl.algos.projections.kl as k; assert kl is k; print('ok')")
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and res.stdout.strip() == "ok", res.stderr[-2000:]


def test_checkpoint_config_with_an_old_target_matches():
    old = {"algo": {"loss": {"_target_": "erl.tce.TCELoss", "num_points": 25}}}
    new = {"algo": {"loss": {"_target_": "erl.algos.tce.TCELoss", "num_points": 25}}}
    assert config_diff(old, new) == []
    other = {"algo": {"loss": {"_target_": "erl.algos.bbrl.BBRLLoss", "num_points": 25}}}
    assert config_diff(old, other) == ["algo.loss._target_: 'erl.tce.TCELoss' -> 'erl.algos.bbrl.BBRLLoss'"]
