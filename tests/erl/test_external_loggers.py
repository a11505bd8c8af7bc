"""logger=tensorboard|wandb (TorchRL's loggers) and the live rerun stream, as config keys."""

from __future__ import annotations

import importlib.util
import socket
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

import erl.run.config  # noqa: F401
from erl.train import train

ROOT = Path(__file__).resolve().parents[2]
TINY = ["task=via_point", "algo=bbrl", "mp=bmp", "progress=false", "eval_every=0", "iterations=3",
        "algo.num_envs=4", "algo.episodes_per_env=2", "algo.policy_epochs=1", "algo.critic_epochs=1",
        "algo.critic.hidden=[8]"]


def _cfg(*overrides):
    with initialize_config_dir(version_base="1.3", config_dir=str(ROOT / "conf")):
        return compose("config", overrides=TINY + list(overrides))


@pytest.mark.skipif(importlib.util.find_spec("tensorboard") is None, reason="needs tensorboard: pip install -e .[loggers]")
def test_tensorboard_events_hold_the_metrics(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    train(_cfg("logger=tensorboard"), tmp_path)
    events = list((tmp_path / "tensorboard").rglob("events.out.tfevents.*"))
    assert events, sorted(p.name for p in tmp_path.rglob("*"))
    acc = EventAccumulator(str(events[0].parent))
    acc.Reload()
    steps = [e.step for e in acc.Scalars("train/return")]
    assert steps == [0, 1, 2]
    assert (tmp_path / "metrics.csv").exists()  # always, beside any logger


@pytest.mark.skipif(importlib.util.find_spec("wandb") is None, reason="needs wandb: pip install -e .[loggers]")
def test_wandb_offline_run_is_written_and_resumed_under_one_id(tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_SILENT", "true")
    train(_cfg("logger=wandb", "logger.wandb.mode=offline"), tmp_path)
    runs = sorted((tmp_path / "wandb").glob("offline-run-*"))
    assert len(runs) == 1 and list(runs[0].glob("run-*.wandb"))
    run_id = runs[0].name.rsplit("-", 1)[-1]
    train(_cfg("logger=wandb", "logger.wandb.mode=offline", "iterations=4", "extend=true"), tmp_path)
    ids = {p.name.rsplit("-", 1)[-1] for p in (tmp_path / "wandb").glob("offline-run-*")}
    assert ids == {run_id}  # the resumed run continues the same W&B run


def test_wandb_mode_is_checked(tmp_path):
    from erl.logging.external import wandb_logger

    with pytest.raises(ValueError, match="logger.wandb.mode must be online, offline or disabled, got 'offlin'"):
        wandb_logger(tmp_path, mode="offlin")


def test_live_rerun_stream_is_a_schema_key_and_a_missing_viewer_does_not_stop_training(tmp_path):
    with socket.socket() as s:  # a port where no viewer listens
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    cfg = _cfg("logger=rerun", f"logger.rerun.stream={url}", "logger.rerun.log_every=1", "logger.rerun.flush_timeout=0.5")
    assert cfg.logger.rerun.stream == url and cfg.logger.rerun.spawn is False
    erl.run.config.validate(cfg)  # no `+` append needed
    with pytest.warns(Warning, match="Flush timed out|failed"):  # said, not raised
        train(cfg, tmp_path)
    assert (tmp_path / "rollouts.rrd").stat().st_size > 0 and (tmp_path / "metrics.csv").exists()
