"""Where erl's Hydra config tree lives.

In a source checkout the configs are the repository's ``conf/``; a wheel ships the same tree
as ``erl/conf`` (``pyproject.toml`` maps it there), so ``erl-train`` works after a plain
``pip install`` too.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["conf_dir"]

_PACKAGE = Path(__file__).resolve().parents[1]  # erl/


def conf_dir() -> Path:
    """Absolute path of the config tree (the folder holding ``config.yaml``): the installed
    package's ``erl/conf`` if present, else the checkout's ``conf/`` next to ``erl/``."""
    candidates = (_PACKAGE / "conf", _PACKAGE.parent / "conf")
    for path in candidates:
        if (path / "config.yaml").is_file():
            return path
    raise FileNotFoundError(
        "erl's Hydra configs were not found; looked for config.yaml in "
        + " and ".join(str(p) for p in candidates)
        + " (install erl from its repository, e.g. pip install -e ., or from a wheel built from it)"
    )
