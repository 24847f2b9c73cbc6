"""Long hauls on dedicated trips (problem.max_haul_km): the policy's instance, the fixed cost,
the wire, evaluation with the trips appended, all re-checked by the independent validator."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from common.config import load_config
from common.errors import ConfigError
from common.model.policy import AttentionModel
from common.vrp import generate
from common.vrp.files import read_solution
from common.vrp.generate import km_per_unit
from common.vrp.haul import dedicated_trip_actions, far_customers, take_out_long_hauls
from common.vrp.solution import check_solution, routes_to_actions
from common.wire.messages import RolloutBatch


def _japan(max_haul_km: float = 0.0, n: int = 12):
    cfg = load_config("japan-proxy", overrides=[f"problem.max_haul_km={max_haul_km}", f"problem.num_customers={n}",
                                                "model.quantum_heads=0", "model.classical_heads=4",
                                                "model.embed_dim=32", "model.ff_hidden=32", "model.decoder_heads=4"])
    return cfg


def _batch(size: int, seed: int, max_haul_km: float):
    """A japan-proxy batch, the limit in model units, and the batch with its long hauls taken out."""
    full = generate(_japan().problem, size, seed)
    limit = max_haul_km / km_per_unit(_japan().problem)
    return full, limit, take_out_long_hauls(full, limit)


def test_far_customers_taken_out_with_their_trips_as_fixed_cost() -> None:
    full, limit, part = _batch(64, 7, 250.0)
    d = (full.locs - full.locs[:, :1]).norm(dim=-1)
    far = far_customers(full, limit)
    assert far.any() and (~far).sum() > 64  # both kinds occur in this batch
    assert torch.equal(far, (d > limit) & (full.demand > 0))
    assert torch.all(part.demand[far] == 0) and torch.equal(part.demand[~far], full.demand[~far])
    assert torch.all(part.locs[far] == full.locs[:, :1].expand_as(full.locs)[far])
    assert part.fixed_cost is not None
    for b in range(64):  # recomputed independently: one out-and-back per capacity load
        want = sum(2 * float(d[b, i]) * math.ceil(float(full.demand[b, i]) / float(full.capacity[b]))
                   for i in range(1, full.num_nodes) if far[b, i])
        assert abs(float(part.fixed_cost[b]) - want) < 1e-4
    # the limit beyond every supplier changes nothing
    assert take_out_long_hauls(full, 10.0) is full


def test_policy_routes_plus_trips_are_feasible_and_costed_by_the_validator() -> None:
    cfg = _japan()
    full, limit, part = _batch(16, 3, 200.0)
    torch.manual_seed(0)
    policy = AttentionModel(cfg).eval()
    with torch.no_grad():
        roll = policy.decode(part, "sample", torch.Generator().manual_seed(1))
    far = far_customers(full, limit)
    for b in range(16):
        trips = dedicated_trip_actions(far[b], full.demand[b], float(full.capacity[b]))
        assert set(trips[::2]) == set(far[b].nonzero().flatten().tolist())
        actions = trips + roll.actions[b].tolist()
        got = check_solution(full.locs[b].double().numpy(), full.demand[b].long().numpy(), int(full.capacity[b]),
                             actions, True, False)
        assert abs(got - float(roll.cost[b])) < 1e-4  # the env's cost includes the dedicated trips


def test_preset_sampler_applies_the_limit_and_rejects_it_elsewhere() -> None:
    cfg = _japan(300.0)
    km = km_per_unit(cfg.problem)
    a = generate(cfg.problem, 200, 5)
    b = take_out_long_hauls(generate(_japan().problem, 200, 5), 300.0 / km)
    assert torch.equal(a.demand, b.demand) and torch.allclose(a.fixed_cost, b.fixed_cost)
    d = (a.locs - a.locs[:, :1]).norm(dim=-1) * km
    assert float(d[a.demand > 0].max()) <= 300.0  # the policy never routes a long haul
    with pytest.raises(ConfigError, match="max_haul_km"):
        load_config("kool-cvrp20", overrides=["problem.max_haul_km=1"])
    with pytest.raises(ConfigError, match="max_haul_km"):
        load_config("japan-proxy", overrides=["problem.max_haul_km=-5"])


def test_an_instance_with_only_long_hauls_decodes_to_nothing() -> None:
    cfg = _japan(n=3)
    full = generate(cfg.problem, 4, 11)
    part = take_out_long_hauls(full, 1e-6)  # every supplier is "far"
    assert float(part.demand.sum()) == 0
    roll = AttentionModel(cfg).eval().decode(part, "greedy")
    assert torch.allclose(roll.cost, part.fixed_cost) and int(roll.actions.abs().sum()) == 0


def test_fixed_cost_crosses_the_wire() -> None:
    cfg = _japan(250.0)
    inst = generate(cfg.problem, 8, 2)
    assert inst.fixed_cost is not None
    msg = RolloutBatch("a0", 0, 0, 1, None, inst, torch.zeros(8, 3, dtype=torch.long), torch.ones(8),
                       -torch.ones(8), None)
    back = RolloutBatch.decode(msg.encode())
    assert torch.allclose(back.inst.fixed_cost, inst.fixed_cost)
    plain = dataclasses.replace(msg, inst=dataclasses.replace(inst, fixed_cost=None))
    assert RolloutBatch.decode(plain.encode()).inst.fixed_cost is None


def test_eval_with_dedicated_trips_writes_valid_solutions(tmp_path: Path) -> None:
    from evaluation.instances import load_instances
    from launch.eval import main
    from learner.trainer import Trainer

    cfg = _japan(250.0)
    cfg.train = dataclasses.replace(cfg.train, epochs=0, val_size=8, ttest_size=8, batch_size=8)
    t = Trainer(cfg, tmp_path / "run", progress=False)
    t.save()
    assert main(["--checkpoint", str(tmp_path / "run"), "--instances", "japan-proxy", "--num", "6",
                 "--out", str(tmp_path / "ev"), "--reference", "none"]) == 0
    for fi in load_instances("japan-proxy", None, 6, 0)[0]:
        routes, stated = read_solution(tmp_path / "ev" / f"{fi.name}.sol")
        cost = check_solution(fi.coords, fi.demand, fi.capacity, routes_to_actions(routes), True, False)
        assert stated is not None and abs(cost - stated) < 1e-3 * cost
        d = np.hypot(*(fi.coords - fi.coords[0]).T)
        for i in np.nonzero(d > 250.0)[0]:  # every long haul on a trip of its own
            assert all(r == [i] for r in routes if i in r)


def test_haul_study_runs_both_variants_on_one_stream(tmp_path: Path) -> None:
    import csv

    from experiments.haul_study import main

    args = ["--seeds", "1", "--epochs", "2", "--batches", "2", "--batch-size", "8", "--val-size", "24",
            "--max-haul-km", "250", "--runs-dir", str(tmp_path), "--run-id", "h", "--threads", "1",
            "--set", "train.ttest_size=16", "--set", "model.embed_dim=16", "--set", "model.ff_hidden=16",
            "--set", "model.quantum_heads=2", "--set", "model.decoder_heads=2"]
    assert main(args) == 0
    with (tmp_path / "h" / "haul.csv").open() as f:
        rows = list(csv.DictReader(f))
    with (tmp_path / "h" / "haul_summary.csv").open() as f:
        summary = {r["kind"]: r for r in csv.DictReader(f)}
    assert [r["kind"] for r in rows] == ["all"] * 3 + ["haul-250"] * 3  # untrained + 2 epochs each
    km = km_per_unit(_japan().problem)
    for kind in ("all", "haul-250"):
        last = [r for r in rows if r["kind"] == kind][-1]
        assert abs(float(summary[kind]["val_km_final"]) - float(last["val_cost"]) * km) < 0.01
        assert float(summary[kind]["val_km_best"]) <= float(summary[kind]["val_km_final"]) + 1e-6
    assert [r["episodes"] for r in rows[:3]] == [r["episodes"] for r in rows[3:]]
    # the same instances: both variants' saved configurations draw the same data stream, and the
    # dedicated-trip variant's instances are the full ones with the long hauls taken out
    import tomllib

    from common.config import config_from_dict
    from common.vrp import stream_seed
    from common.wire.protocol import Stream

    cfgs = {k: config_from_dict(tomllib.loads((tmp_path / "h" / f"{k}-s0" / "config.toml").read_text()))
            for k in ("all", "haul-250")}
    assert cfgs["all"].train == cfgs["haul-250"].train and cfgs["all"].problem.max_haul_km == 0
    seed = stream_seed(cfgs["all"].train.seed, Stream.DATA, 0, 0)
    full, haul = (generate(cfgs[k].problem, 8, seed) for k in ("all", "haul-250"))
    far = (haul.demand == 0) & (full.demand > 0)
    assert bool(far.any())  # japan-proxy at 250 km: some episode has a long haul
    assert torch.equal(full.demand[~far], haul.demand[~far]) and torch.equal(full.locs[~far], haul.locs[~far])
    assert torch.equal(haul.locs[far], haul.locs[:, :1].expand_as(haul.locs)[far])  # moved onto the depot
    assert haul.fixed_cost is not None and bool((haul.fixed_cost[far.any(1)] > 0).all())
    with pytest.raises(ConfigError, match="japan-proxy"):
        main([*args[:-10], "--preset", "paper", "--run-id", "h2"])
    with pytest.raises(ConfigError, match="already holds"):
        main(args)
