"""Nothing silent: the trainer's heartbeat (progress.json, log lines) and the supervisor's lines from it."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import pytest

from learner import trainer as trainer_mod
from learner.trainer import Heartbeat, Trainer
from supervision.watch import progress_line
from tests.helpers import Clock, small_config


def test_heartbeat_rate_and_time_left(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                      caplog: pytest.LogCaptureFixture) -> None:
    clock = Clock()
    monkeypatch.setattr(trainer_mod.time, "monotonic", clock)
    path = tmp_path / "progress.json"
    hb = Heartbeat(path, batches=100, batch_size=64, log_lines=True, every=2.0, log_every=30.0)
    hb.begin(done=20)  # a resumed epoch: 20 batches were done before this clock started
    clock.t += 10.0
    with caplog.at_level(logging.INFO, logger="learner.trainer"):
        hb.step(3, 40)  # 20 batches in 10 s: 2 per second, 60 left -> 30 s
    p = json.loads(path.read_text())
    assert p["phase"] == "training" and p["batches_done"] == 40 and p["batches"] == 100
    assert p["instances_per_s"] == pytest.approx(128.0) and p["epoch_left_s"] == pytest.approx(30.0)
    assert progress_line(p) == "epoch 3: 40/100 batches, 128 inst/s, about 30 s left in the epoch"
    assert not caplog.records  # the first log line comes after log_every seconds
    clock.t += 1.0
    hb.step(3, 42)
    assert json.loads(path.read_text())["batches_done"] == 40  # at most every 2 s
    clock.t += 29.0
    with caplog.at_level(logging.INFO, logger="learner.trainer"):
        hb.step(3, 100)
    assert "epoch 3: 100/100 batches" in caplog.text
    hb.epoch_end(3)
    assert progress_line(json.loads(path.read_text())) == "epoch 3: epoch end (baseline test, validation, checkpoint)"
    clock.t += 42.0
    hb.epoch_end_done()
    assert hb.last_epoch_end_s == pytest.approx(42.0) and "the last took 42 s" in hb.epoch_end_estimate()
    hb.epoch_end(4)
    assert progress_line(json.loads(path.read_text())).endswith("about 42 s (the last one's time)")


def test_a_run_leaves_its_progress_file(tmp_path: Path) -> None:
    Trainer(small_config("kool-cvrp20", epochs=1), tmp_path / "r", progress=False).run()
    p = json.loads((tmp_path / "r" / "progress.json").read_text())
    assert p["phase"] == "epoch end" and p["epoch"] == 0
