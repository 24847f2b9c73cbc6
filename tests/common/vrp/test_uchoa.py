"""CVRPLIB-like instances (the X recipe) and training across sizes."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from common.config import load_config
from common.errors import ConfigError
from common.vrp import generate
from common.vrp.files import FileInstance
from common.vrp.generate import batch_size_n, generate_sets, set_sizes
from common.vrp.uchoa import generate_uchoa
from learner.trainer import Trainer
from tests.helpers import small_config


@pytest.mark.parametrize("split", [False, True])
def test_the_recipe_and_the_test_time_frame(split: bool) -> None:
    raw = generate_uchoa(60, 400, torch.Generator().manual_seed(3), split, raw=True)
    inst = generate_uchoa(60, 400, torch.Generator().manual_seed(3), split)
    assert torch.equal(raw.demand, inst.demand) and torch.equal(raw.capacity, inst.capacity)
    xy = raw.locs
    assert xy.min() >= 0 and xy.max() <= 1000 and torch.equal(xy, xy.round())  # the integer grid
    d = raw.demand[:, 1:]
    assert (raw.demand[:, 0] == 0).all() and d.min() >= 1 and d.max() <= 100 and torch.equal(d, d.round())
    # capacity: ceil(r * sum d / n) with r in [3, 25]; CVRP: at least the largest demand
    r = raw.capacity * 60 / d.sum(1)
    free = raw.capacity > d.max(1).values
    assert (r[free] >= 3 - 1e-9).all() and (r[free] <= 25 + 60 / d.sum(1)[free] + 1e-9).all()
    if not split:
        assert (raw.capacity >= d.max(1).values).all()
    # every instance in the frame a file gets at test time (FileInstance.normalised)
    for i in range(0, 400, 37):
        fi = FileInstance("x", xy[i].double().numpy(), raw.demand[i].long().numpy(), int(raw.capacity[i]), split)
        assert np.allclose(fi.normalised()[0], inst.locs[i].double().numpy(), atol=1e-6)
    # the recipe's variety: unitary demands, large demands, depots at a corner and in the centre
    assert bool((d == 1).all(1).any()) and bool((d.max(1).values > 50).any())
    assert bool((xy[:, 0] == 0).all(1).any())  # an eccentric depot
    assert bool((xy[:, 0] == 500).all(1).any())  # a central one


def test_route_size_uniform_gives_more_long_routes_and_a_bad_value_is_refused() -> None:
    """route_size="uniform": r uniform on [3, 25] (a long route, r > 15, with probability 10/22),
    against the triangular X recipe's (25 - 15)^2 / (22 * 19); the rest of the recipe unchanged."""
    def sizes(kind: str) -> tuple[torch.Tensor, object]:
        raw = generate_uchoa(50, 4000, torch.Generator().manual_seed(9), True, raw=True, route_size=kind)
        return raw.capacity * 50 / raw.demand[:, 1:].sum(1), raw  # ceil() adds < 50 / sum(d) to r

    r_x, x = sizes("x")
    r_u, u = sizes("uniform")
    assert torch.equal(x.locs, u.locs) and torch.equal(x.demand, u.demand)  # same draws, other capacity
    assert r_u.min() >= 3 and r_u.max() <= 25 + 50 / u.demand[:, 1:].sum(1).min()
    assert float((r_u > 15).float().mean()) == pytest.approx(10 / 22, abs=0.03)
    assert float((r_x > 15).float().mean()) == pytest.approx(100 / 418, abs=0.03)
    assert float(r_u.mean()) == pytest.approx(14.0, abs=0.4)  # uniform: (3 + 25) / 2, plus the ceil
    # mixed: each instance x's or uniform's size from the same uniform, half each
    r_m, m = sizes("mixed")
    assert torch.equal(m.locs, u.locs) and torch.equal(m.demand, u.demand)
    same_x, same_u = torch.isclose(r_m, r_x), torch.isclose(r_m, r_u)
    assert bool((same_x | same_u).all()) and float(same_x.float().mean()) == pytest.approx(0.5, abs=0.03)
    assert float((r_m > 15).float().mean()) == pytest.approx((10 / 22 + 100 / 418) / 2, abs=0.03)
    with pytest.raises(ValueError, match="route_size"):
        generate_uchoa(5, 2, torch.Generator(), False, route_size="long")
    cfg = load_config("general-cvrp")
    cfg.problem.route_size = "long"
    with pytest.raises(ConfigError, match="problem.route_size"):
        cfg.validate()


def test_clustered_customers_are_close_to_their_seeds() -> None:
    """Clustered instances have far shorter nearest-neighbour distances than uniform ones."""
    raw = generate_uchoa(100, 300, torch.Generator().manual_seed(5), False, raw=True)
    c = raw.locs[:, 1:]
    nn = torch.cdist(c, c).add(torch.eye(100) * 1e9).min(-1).values.mean(-1)  # mean nearest-neighbour distance
    uniform_nn = 0.5 * 1000 / math.sqrt(100)  # the expectation for 100 uniform points on the square
    assert float(nn.max()) > 0.8 * uniform_nn and float(nn.min()) < 0.4 * uniform_nn


def test_one_size_per_batch_drawn_from_its_seed() -> None:
    p = load_config("general-cvrp").problem
    sizes = {batch_size_n(p, s) for s in range(200)}
    assert min(sizes) >= 20 and max(sizes) <= 100 and len(sizes) > 40
    a, b = generate(p, 4, 11), generate(p, 4, 11)
    assert a.num_nodes == batch_size_n(p, 11) + 1 and torch.equal(a.locs, b.locs)
    fixed = load_config("kool-cvrp20").problem
    assert {batch_size_n(fixed, s) for s in range(20)} == {20}


def test_sets_to_measure_on_hold_every_size_alike_and_one_size_problems_keep_their_set() -> None:
    p = load_config("general-cvrp").problem
    assert set_sizes(p, 1000) == [20, 30, 40, 50, 60, 70, 80, 90, 100]
    sets = generate_sets(p, 1000, 7)
    assert [b.num_nodes - 1 for b in sets] == set_sizes(p, 1000)
    counts = [b.batch_size for b in sets]
    assert sum(counts) == 1000 and max(counts) - min(counts) <= 1
    again = generate_sets(p, 1000, 7)
    assert all(torch.equal(a.locs, b.locs) and torch.equal(a.demand, b.demand) for a, b in zip(sets, again))
    assert not torch.equal(generate_sets(p, 1000, 8)[0].locs, sets[0].locs)
    assert set_sizes(p, 2) == [20, 100] and [b.batch_size for b in generate_sets(p, 2, 7)] == [1, 1]
    p.num_customers, p.num_customers_max = 8, 10
    assert set_sizes(p, 100) == [8, 9, 10]
    fixed = load_config("kool-cvrp20").problem  # one size: the very set generate draws
    (one,) = generate_sets(fixed, 10, 3)
    ref = generate(fixed, 10, 3)
    assert torch.equal(one.locs, ref.locs) and torch.equal(one.demand, ref.demand)


def test_a_run_trains_across_sizes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A small general-cvrp run: batches of several sizes pass the intake and train."""
    import learner.sources as sources

    cfg = small_config("general-cvrp", epochs=1)
    cfg.problem.num_customers, cfg.problem.num_customers_max = 8, 16
    seen: list[int] = []
    real = sources.training_batch

    def spy(cfg, seed, device="cpu"):  # type: ignore[no-untyped-def]
        inst = real(cfg, seed, device)
        seen.append(inst.num_nodes - 1)
        return inst

    monkeypatch.setattr(sources, "training_batch", spy)
    trainer = Trainer(cfg.validate(), tmp_path / "r", progress=False)
    rows = trainer.run()
    assert len(rows) == 1 and math.isfinite(rows[0]["val_cost"])
    assert rows[0]["accepted_batches"] == cfg.train.batches_per_epoch
    assert len(set(seen)) > 1 and all(8 <= n <= 16 for n in seen)  # training batches of several sizes

    # validation, norm calibration and the baseline's held set: every size of the range alike
    sizes = set_sizes(cfg.problem, 1000)
    assert sizes == list(range(8, 17))
    assert [b.num_nodes - 1 for b in trainer.val_set] == sizes
    assert sum(b.batch_size for b in trainer.val_set) == cfg.train.val_size
    assert [b.num_nodes - 1 for b in trainer.core.calib_set] == sizes
    baseline = trainer.core.baseline
    inner = getattr(baseline, "inner", baseline)
    assert [b.num_nodes - 1 for b in inner.held_set(0)] == sizes
    # the row's validation: the mean greedy cost of all the sets' instances, recomputed set by set
    policy = trainer.core.policy.eval()
    with torch.no_grad():
        costs = [policy.decode(b, "greedy").cost for b in trainer.val_set]
    ref = float(torch.cat(costs).sum()) / cfg.train.val_size
    assert rows[0]["val_cost"] == pytest.approx(ref, rel=1e-5)
