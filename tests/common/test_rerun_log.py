"""Rerun: the recording read back with Rerun's own reader holds what the run logged."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from common.rerun_log import open_recording, read_recording, route_trips
from learner.checkpoint import latest_checkpoint
from learner.trainer import Trainer, attention_paths, policy_from_checkpoint
from tests.helpers import check_curves, series, small_config


def test_serial_recording_matches_metrics_and_routes(tmp_path: Path) -> None:
    cfg = small_config("paper", epochs=2)
    run = tmp_path / "run"
    t = Trainer(cfg, run, progress=False, recorder=open_recording("rr-serial", "learner", "save", run,
                                                                  send_blueprint=True, attention=attention_paths(cfg)))
    t.run()
    t.log.recorder.close()
    rec = read_recording(run / "recording.rrd")
    check_curves(run, rec)
    steps = series(rec, "/train/step/cost")
    assert sorted(steps) == list(range(1, 2 * cfg.train.batches_per_epoch + 1))  # one value per update
    # the last logged routes are the final checkpoint's greedy routes, point for point
    policy, _, _ = policy_from_checkpoint(latest_checkpoint(run / "checkpoints"))
    with torch.no_grad():
        out = policy.decode(t.log.show, "greedy")
    for i in range(t.log.show.batch_size):
        strips = rec[f"/routes/{i}/trips"]["LineStrips2D:strips"][-1]
        xy = t.log.show.locs[i].numpy()
        trips = route_trips(out.actions[i].tolist())
        assert len(strips) == len(trips)
        for strip, trip in zip(strips, trips):
            assert np.allclose(np.array(strip), xy[[0, *trip, 0]], atol=1e-6)
        depot = rec[f"/routes/{i}/depot"]["Points2D:positions"][-1]
        assert np.allclose(depot, xy[:1])
    layers = [k for k in rec if k.startswith("/attention/layer")]
    assert len(layers) == cfg.model.encoder_layers * cfg.model.quantum_heads
    assert (run / "curves.png").stat().st_size > 0 and (run / "routes.png").stat().st_size > 0


def test_no_rerun_writes_no_recording(tmp_path: Path) -> None:
    r = open_recording("x", "learner", "none", tmp_path)
    r.scalars("train", {"cost": 1.0}, 0)
    r.close()
    assert not list(tmp_path.glob("*.rrd"))


def test_a_second_recording_never_overwrites_the_first(tmp_path: Path) -> None:
    for v in range(2):
        r = open_recording("again", "learner", "save", tmp_path)
        r.scalars("train", {"cost": float(v)}, v)
        r.close()
    assert sorted(p.name for p in tmp_path.glob("*.rrd")) == ["recording.1.rrd", "recording.rrd"]
    assert series(read_recording(tmp_path / "recording.rrd"), "/train/cost") == {0: 0.0}
    assert series(read_recording(tmp_path / "recording.1.rrd"), "/train/cost") == {1: 1.0}
