"""The wheel holds every package, the MJCF assets and the Hydra configs, and erl finds its
configs when it runs from an unpacked wheel instead of the checkout."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    # build from a copy: setuptools reuses a build/ folder in the source tree, whose stale
    # files would hide what the current pyproject.toml leaves out
    src = tmp_path_factory.mktemp("src") / "erl"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".git", "build", "logs", "*.egg-info", "__pycache__", "*.so"))
    out = tmp_path_factory.mktemp("wheel")
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(out), str(src)],
        capture_output=True, text=True,
    )
    if proc.returncode != 0:
        pytest.fail(f"pip wheel failed:\n{proc.stderr[-2000:]}")
    (path,) = out.glob("erl-*.whl")
    return path


def _tracked(pattern: str) -> set[str]:
    return {str(p.relative_to(ROOT)) for p in ROOT.glob(pattern) if "__pycache__" not in p.parts}


def test_wheel_holds_every_module_asset_and_config(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    modules = set().union(*(_tracked(f"{pkg}/**/*.py") for pkg in ("mp", "tasks", "erl")))
    assert modules and modules <= names, f"missing from the wheel: {sorted(modules - names)}"
    assets = _tracked("tasks/assets/*.xml")
    assert assets and assets <= names
    configs = {"erl/" + c for c in _tracked("conf/**/*.yaml")}
    assert len(configs) > 10 and configs <= names, f"configs missing from the wheel: {sorted(configs - names)}"
    assert not [n for n in names if n.endswith((".so", ".pyd", ".c"))], "erl is pure Python: no compiled parts"


@pytest.mark.long
def test_unpacked_wheel_composes_its_own_configs(wheel, tmp_path):
    zipfile.ZipFile(wheel).extractall(tmp_path)
    code = (
        "import erl, erl.run.paths; "
        "print(erl.__file__); print(erl.run.paths.conf_dir())"
    )
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    module, conf = proc.stdout.split()
    assert Path(module).is_relative_to(tmp_path) and Path(conf) == tmp_path / "erl" / "conf"
    # the Hydra app composes from there (--cfg job prints the config and exits without training)
    proc = subprocess.run([sys.executable, "-m", "erl.train", "--cfg", "job", "mp=prodmp"],
                          capture_output=True, text=True, env=env, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "alpha_phase" in proc.stdout  # conf/mp/prodmp.yaml was read
