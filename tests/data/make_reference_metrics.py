"""Writes the reference metrics of tests/erl/test_same_maths.py from a checkout of erl.

The committed files under ``reference_metrics/`` were made by the commit named in their
folder's README, before the shared-covariance training path:

    git worktree add /tmp/base a367dd0 && (cd /tmp/base && python setup.py build_ext --inplace)
    PYTHONPATH=/tmp/base python tests/data/make_reference_metrics.py /tmp/base tests/data/reference_metrics
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

#: name → overrides; every case runs with seed 3 on one thread, CSV logging only
CASES = {
    "via_point_tce_bmp": ["task=via_point", "algo=tce", "mp=bmp", "iterations=4", "eval_every=1", "num_eval=4"],
    "via_point_bbrl_prodmp": ["task=via_point", "algo=bbrl", "mp=prodmp", "iterations=4", "eval_every=1", "num_eval=4"],
    "box_pushing_tce_bmp": ["task=box_pushing_dense", "algo=tce", "mp=bmp", "iterations=2", "eval_every=0"],
    "box_pushing_tce_prodmp": ["task=box_pushing_dense", "algo=tce", "mp=prodmp", "iterations=2", "eval_every=0"],
    "box_pushing_bbrl_bmp": ["task=box_pushing_dense", "algo=bbrl", "mp=bmp", "iterations=2", "eval_every=0"],
}
COMMON = ["logger=csv", "progress=false", "seed=3", "num_threads=1", "algo.num_envs=8", "algo.episodes_per_env=2",
          "algo.policy_epochs=5", "algo.critic_epochs=5"]


def run(root: Path, name: str, out: Path) -> Path:
    """Train case ``name`` with the configs of checkout ``root`` into ``out / name``."""
    import erl.run.config  # noqa: F401
    from erl.train import train

    torch.set_num_threads(1)
    with initialize_config_dir(version_base="1.3", config_dir=str(root / "conf")):
        cfg = compose("config", overrides=COMMON + CASES[name])
    train(cfg, out / name)
    return out / name / "metrics.csv"


if __name__ == "__main__":
    root, out = Path(sys.argv[1]).resolve(), Path(sys.argv[2]).resolve()
    for case in CASES:
        csv = run(root, case, out / "runs")
        (out / f"{case}.csv").write_bytes(csv.read_bytes())
