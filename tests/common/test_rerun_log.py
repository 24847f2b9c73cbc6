"""Rerun: the recording read back with Rerun's own reader holds what the run logged."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from common.rerun_log import open_recording, read_recording, route_trips
from learner.checkpoint import latest_checkpoint, policy_from_checkpoint
from learner.trainer import Trainer, attention_paths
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
    steps = series(rec, "/train/step/costs/cost")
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


def test_route_labels_split_deliveries_only(tmp_path: Path) -> None:
    """Every label is on hover; a customer served by several trips gets one, and the route's text
    lists the split customers."""
    r = open_recording("labels", "learner", "save", tmp_path)
    locs = torch.tensor([[0.5, 0.5], [0.1, 0.1], [0.9, 0.2], [0.4, 0.9]])
    demand = torch.tensor([0.0, 0.6, 0.7, 0.3])
    r.route("routes/0", locs, demand, 1.0, torch.tensor([1, 2, 0, 2, 3, 0]), 3.0, 0, True)
    r.close()
    rec = read_recording(tmp_path / "recording.rrd")
    split = rec["/routes/0/split_deliveries"]
    assert split["Points2D:labels"][-1] == ["0.40 (trip 1) + 0.30 (trip 2)"]
    assert split["Points2D:show_labels"][-1] == [False]  # on hover: labels never pile up on a route
    text = rec["/routes/0/cost"]["TextDocument:text"][-1][0]
    assert text.startswith("cost 3.0000, 2 trips, 1 split customers")
    assert "customer 2: 0.40 (trip 1) + 0.30 (trip 2)" in text  # listed beside the route instead
    assert np.allclose(split["Points2D:positions"][-1], [[0.9, 0.2]])
    assert rec["/routes/0/deliveries"]["Points2D:labels"][-1] == ["0.60", "0.40", "0.30", "0.30"]
    for entity in ("/routes/0/deliveries", "/routes/0/trips"):
        kind = "LineStrips2D" if entity.endswith("trips") else "Points2D"
        assert rec[entity][f"{kind}:show_labels"][-1] == [False]


def test_curves_are_grouped_by_scale() -> None:
    from common.rerun_log import blueprint, metric_path

    assert metric_path("/train", "val_cost") == "/train/costs/val_cost"
    assert metric_path("/train", "instances_per_s") == "/train/throughput/instances_per_s"
    assert metric_path("/train", "lr") == "/train/learning_rate/lr"
    assert metric_path("/train/step", "grad_norm") == "/train/step/signals/grad_norm"
    left, middle, _ = blueprint(None, ["a0", "a1"]).root_container.contents
    epoch, step = left.contents
    assert [v.origin for v in epoch.contents] == [f"/train/{g}" for g in
                                                  ("costs", "throughput", "signals", "learning_rate", "shares")]
    assert [v.origin for v in step.contents] == [f"/train/step/{g}" for g in ("costs", "signals", "shares")]
    actors = middle.contents[1]
    assert [(v.origin, v.name) for v in actors.contents] == [("/actors/a0/route", "actor a0: latest route"),
                                                              ("/actors/a1/route", "actor a1: latest route")]


def test_the_gateways_panels_hold_one_quantity_each_and_colour_placements_by_use(tmp_path: Path) -> None:
    """Rates per second, latency, queue and utilisation on plots of their own (shots no longer
    flatten calls); each placement's colour follows the circuits it ran, its count on hover."""
    from common.rerun_log import GATEWAY_GROUPS, blueprint

    r = open_recording("gw", "gateway", "save", tmp_path)
    coords = {q: (float(q), 0.0) for q in range(6)}
    r.chip(list(range(6)), [(q, q + 1) for q in range(5)], coords,
           {"factorized": [(0, 1), (2, 3), (4, 5)], "line6": [(0, 1, 2, 3, 4, 5)]})
    r.placement_use({"factorized": [((0, 1), 30), ((2, 3), 15), ((4, 5), 0)], "line6": [((0, 1, 2, 3, 4, 5), 0)]})
    r.gateway_stats({"calls_per_s": 4.0, "shots_per_s": 2e6, "latency_ms": 120.0, "utilisation": 0.5})
    r.close()
    rec = read_recording(tmp_path / "recording-gateway.rrd")
    logged = {e: rec[e]["Scalars:scalars"][-1][0] for e in rec if e.startswith("/qpu/stats/")}
    assert logged == {"/qpu/stats/rates/calls_per_s": 4.0, "/qpu/stats/shots/shots_per_s": 2e6,
                      "/qpu/stats/latency/latency_ms": 120.0, "/qpu/stats/utilisation/utilisation": 0.5}
    plc = rec["/qpu/chip/placements/factorized"]
    rgb = [[(int(c) >> 24, (int(c) >> 16) & 255, (int(c) >> 8) & 255) for c in row]  # packed RGBA
           for row in plc["LineStrips2D:colors"]]
    assert rgb[0] == [(200, 200, 200)] * 3  # none used yet: all grey
    assert rgb[-1] == [(190, 0, 0), (222, 85, 0), (200, 200, 200)]  # most used, half as much, unused
    assert plc["LineStrips2D:labels"][-1][0] == "factorized on 0-1: 30 circuits"
    unused = rec["/qpu/chip/placements/line6"]
    assert len(unused["LineStrips2D:strips"]) == 1 and unused["Clear:is_recursive"] == [[False]]  # then cleared
    right = blueprint(None, ["a0"]).root_container.contents[2]
    tabs = right.contents[1]
    assert [v.origin for v in tabs.contents] == [f"/qpu/stats/{g}" for g, _, _ in GATEWAY_GROUPS]
    assert right.contents[0].contents == ["/actors/a0/gateway/batch_seconds"]


def test_a_recording_past_its_size_limit_keeps_scalars_then_stops_and_a_restart_adds_no_part(tmp_path: Path) -> None:
    """Routes stop once the file passes the limit, scalars go on until 1.25 times it, then nothing;
    the role restarted with its recording past the limit opens no new part."""
    n = 40
    locs, demand = torch.rand(n + 1, 2), torch.randint(1, 10, (n + 1,)).float()
    actions = torch.tensor([a for c in range(1, n + 1) for a in (c, 0)])
    limit_mb = 0.25  # the layout sent first is ~100 kB, a route ~14 kB, a scalar ~1 kB
    r = open_recording("big", "actor-a0", "save", tmp_path, max_mb=limit_mb)
    r.CHECK_S = 0.0  # look at the size at every log
    assert r.rec is not None and r.path is not None
    levels: list[str] = []
    for v in range(400):
        r.route("actors/a0/route", locs, demand, 10.0, actions, 1.0, v)
        r.scalars("train", {"cost": float(v)}, v)
        r.rec.flush()
        levels.append(r.level)
        if r.level == "off":
            break
    written = r.size()
    r.close()
    assert levels[0] == "full" and "scalars" in levels and levels[-1] == "off"
    first_scalars_only = levels.index("scalars")
    rec = read_recording(tmp_path / "recording-actor-a0.rrd")
    route_versions = sorted(rec["/actors/a0/route/trips"]["policy_version"])
    cost_versions = sorted(series(rec, "/train/cost"))
    # every route logged while full, none after; the scalars until the recorder went off
    assert route_versions == list(range(first_scalars_only))
    assert cost_versions == list(range(len(levels) - 1))
    assert limit_mb * 2**20 < written < 1.25 * limit_mb * 2**20 + 64 * 1024  # at most one route's worth past it
    size = (tmp_path / "recording-actor-a0.rrd").stat().st_size
    assert size < 2 * limit_mb * 2**20  # Rerun's index, written at the close (one chunk per log here: the most)
    again = open_recording("big", "actor-a0", "save", tmp_path, max_mb=limit_mb)
    assert not again.enabled and not (tmp_path / "recording-actor-a0.1.rrd").exists()
    roomy = open_recording("big", "actor-a0", "save", tmp_path, max_mb=10 * limit_mb)  # a new limit: a new part
    assert roomy.enabled and roomy.earlier_bytes == size
    roomy.close()
