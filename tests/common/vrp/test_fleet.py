"""The fleet bound: the env's mask against brute force, the polish and the files that state a fleet."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from common.errors import InstanceError
from common.model.policy import AttentionModel, best_augmented
from common.vrp import Instances, VRPState, actions_to_routes, check_solution, feasible_mask, routes_to_actions
from common.vrp.files import read_instance
from common.vrp.reference import merge_routes, polish
from tests.helpers import dist, partitions, small_config, tiny


def bounded_optimum(c: np.ndarray, demand: np.ndarray, cap: int, fleet: int) -> float:
    """The CVRP optimum with at most `fleet` routes: set partitions, each trip's best order."""
    import itertools

    best = math.inf
    for part in partitions(list(range(1, len(demand)))):
        if len(part) > fleet or any(sum(demand[i] for i in r) > cap for r in part):
            continue
        total = 0.0
        for r in part:
            total += min(sum(dist(c, a, b) for a, b in zip((0, *p), (*p, 0))) for p in itertools.permutations(r))
        best = min(best, total)
    return best


def instance(c: np.ndarray, d: np.ndarray, cap: float, split: bool, fleet: int | None) -> Instances:
    return Instances(torch.tensor(c, dtype=torch.float64)[None], torch.tensor(d, dtype=torch.float64)[None],
                     torch.tensor([float(cap)], dtype=torch.float64), split,
                     fleet=None if fleet is None else torch.tensor([float(fleet)], dtype=torch.float64))


def every_episode(inst: Instances) -> list[tuple[float, int]]:
    """(cost, vehicles) of every complete episode the env's mask allows (depth first)."""
    out = []

    def go(s: VRPState) -> None:
        if s.all_finished():
            out.append((float(s.cost()[0]), int(s.trips[0])))
            return
        for a in torch.nonzero(s.feasible()[0]).flatten().tolist():
            go(s.update(torch.tensor([a])))

    go(VRPState.initialize(inst))
    return out


@pytest.mark.parametrize("seed", range(3))
def test_bounded_mask_reaches_exactly_the_plans_within_the_fleet(seed: int) -> None:
    """Tiny CVRPs with the fewest vehicles that fit: every episode the bounded mask allows has at
    most that many routes (or went past the fleet only where it was stuck), the best of them is the
    brute-force optimum within the fleet, and the unbounded mask's best is no worse."""
    c, d = tiny(seed, 6, 10, 6)
    fleet = next(k for k in range(1, 7) if bounded_optimum(c, d, 10, k) < math.inf)
    opt = bounded_optimum(c, d, 10, fleet)
    bounded = every_episode(instance(c, d, 10, False, fleet))
    within = [cost for cost, k in bounded if k <= fleet]
    assert min(within) == pytest.approx(opt, abs=1e-9)
    unbounded = every_episode(instance(c, d, 10, False, None))
    assert min(cost for cost, _ in unbounded) <= opt + 1e-9
    # every plan within the fleet is still there: as many within-fleet episodes under either mask
    assert len(within) == sum(1 for _, k in unbounded if k <= fleet)
    assert len(bounded) < len(unbounded)  # and plans beyond it were cut


def test_stuck_vehicle_goes_back_anyway_and_is_counted() -> None:
    """Three demands of 6 with capacity 10 need three vehicles whatever the fleet: with a fleet of
    2 (the total, 18, fits 2 x 10) the episode still finishes, and the rollout says it is beyond."""
    c = np.array([[0.5, 0.5], [0.1, 0.1], [0.9, 0.1], [0.5, 0.9]])
    d = np.array([0, 6, 6, 6])
    inst = instance(c, d, 10, False, 2)
    episodes = every_episode(inst)
    assert episodes and all(k == 3 for _, k in episodes)
    policy = AttentionModel(small_config("kool-cvrp20")).double().eval()
    with torch.no_grad():
        out = policy.decode(inst, "greedy")
    assert bool(out.beyond_fleet[0]) and len(actions_to_routes(out.actions[0].tolist())) == 3


@pytest.mark.parametrize("seed", range(4))
def test_sdvrp_episodes_stay_within_the_fewest_vehicles(seed: int) -> None:
    """SDVRP with fleet ceil(total / capacity): sampled episodes of a random policy never need more
    (the rule is exact when deliveries split), and their costs re-check with the validator."""
    rng = np.random.default_rng(seed)
    n, cap = 12, 10
    c = rng.random((n + 1, 2))
    d = rng.integers(1, 15, n + 1)
    d[0] = 0
    fleet = math.ceil(d.sum() / cap)
    torch.manual_seed(seed)
    policy = AttentionModel(small_config("kool-sdvrp20")).double().eval()
    inst = instance(c, d, cap, True, fleet).repeat(64)
    with torch.no_grad():
        out = policy.decode(inst, "sample", torch.Generator().manual_seed(seed))
    assert not bool(out.beyond_fleet.any())
    for row, cost in zip(out.actions.tolist(), out.cost.tolist()):
        assert len(actions_to_routes(row)) <= fleet
        assert check_solution(c, d, cap, row, True, False) == pytest.approx(cost, rel=1e-9)


def test_no_fleet_leaves_the_mask_as_it_was() -> None:
    """fleet_room None, or room for everything, gives the unbounded mask; none left forbids the depot."""
    torch.manual_seed(0)
    rem = torch.randint(0, 5, (50, 8)).float()
    rem[:, 0] = 0
    load = torch.randint(0, 10, (50,)).float()
    cur = torch.randint(0, 8, (50,))
    for split in (True, False):
        plain = feasible_mask(rem, load, cur, split)
        assert torch.equal(plain, feasible_mask(rem, load, cur, split, torch.full((50,), 1e9)))
        none_left = feasible_mask(rem, load, cur, split, torch.zeros(50))
        open_ = plain[:, 1:].any(-1) & (rem.sum(-1) > 0)
        assert not none_left[open_, 0].any()  # a customer to go to: the depot is closed
        assert torch.equal(none_left[:, 1:], plain[:, 1:])


def test_augmented_decoding_prefers_a_route_within_the_fleet() -> None:
    """best_augmented ranks every copy beyond the fleet after every copy within it."""
    c, d = tiny(3, 7, 10, 6)
    fleet = next(k for k in range(1, 8) if bounded_optimum(c, d, 10, k) < math.inf)
    policy = AttentionModel(small_config("kool-cvrp20")).double().eval()
    inst = instance(c, d, 10, False, fleet)
    with torch.no_grad():
        every = policy.decode(inst.augment(8), "greedy")
        best = best_augmented(policy, inst, 8)
    within = ~every.beyond_fleet
    if bool(within.any()):
        assert not bool(best.beyond_fleet[0])
        assert float(best.cost[0]) == pytest.approx(float(every.cost[within].min()))
    else:
        assert float(best.cost[0]) == pytest.approx(float(every.cost.min()))


def test_merge_routes_keeps_every_piece() -> None:
    pieces = [(1, 5), (2, 1), (3, 2), (4, 7), (5, 1)]
    routes = [[0], [1], [2], [3], [4]]
    merged = merge_routes(routes, pieces, 2)
    assert len(merged) == 2 and sorted(k for r in merged for k in r) == [0, 1, 2, 3, 4]
    assert merge_routes(routes, pieces, 9) == routes


def test_polish_within_the_fleet_from_a_start_beyond_it(data_dir: Path) -> None:
    """P-n16-k8 from one route per customer (15 vehicles): the polish with the file's fleet of 8
    returns a solution of at most 8 routes, validated, no better than the 8-vehicle optimum (450);
    unbounded it keeps any vehicle count."""
    fi = read_instance(data_dir / "P-n16-k8.vrp")
    assert fi.fleet == 8
    start = routes_to_actions([[i] for i in range(1, fi.num_customers + 1)])
    pol = polish(fi.coords, fi.demand, fi.capacity, False, True, start, 1.0, fleet=fi.fleet)
    assert pol.improved and len(actions_to_routes(pol.actions)) <= 8
    assert fi.cost(pol.actions) == pytest.approx(pol.cost) and pol.cost >= 450 - 1e-9
    assert "8 vehicles" in pol.source
    free = polish(fi.coords, fi.demand, fi.capacity, False, True, start, 0.5)
    assert free.improved and fi.cost(free.actions) == pytest.approx(free.cost)


def test_polish_keeps_the_policy_beyond_the_fleet_when_none_fits_and_says_so(data_dir: Path) -> None:
    """A fleet too small for any solution: PyVRP finds none within it, the policy's routes stay
    and the source names the vehicles; the validator's cost is kept."""
    fi = read_instance(data_dir / "P-n16-k8.vrp")
    start = routes_to_actions([[i] for i in range(1, fi.num_customers + 1)])
    pol = polish(fi.coords, fi.demand, fi.capacity, False, True, start, 0.3, fleet=2)
    assert not pol.improved and pol.actions == start
    assert "15 vehicles of 2" in pol.source and "no feasible solution with 2 vehicles" in pol.source


def test_files_state_their_fleet(tmp_path: Path, data_dir: Path) -> None:
    """The classic sets' comment, a VEHICLES field (which wins), none (X), and a bad VEHICLES value
    as a one-line InstanceError."""
    assert read_instance(data_dir / "A-n32-k5.vrp").fleet == 5
    text = (data_dir / "A-n32-k5.vrp").read_text()
    for body, want in ((text.replace("CAPACITY", "VEHICLES : 7\nCAPACITY", 1), 7),
                       (text.replace("No of trucks: 5", "Min no of trucks: 6"), 6),
                       (text.replace("No of trucks: 5, ", ""), None)):
        f = tmp_path / "x.vrp"
        f.write_text(body)
        assert read_instance(f).fleet == want
    for bad in ("0", "2.5", "many"):
        f = tmp_path / "bad.vrp"
        f.write_text(text.replace("CAPACITY", f"VEHICLES : {bad}\nCAPACITY", 1))
        with pytest.raises(InstanceError, match="VEHICLES") as err:
            read_instance(f)
        assert "\n" not in str(err.value)


def test_fleet_option_values(data_dir: Path) -> None:
    """--fleet file takes the file's count, none nothing, K every instance K; anything else one line."""
    from common.errors import ConfigError
    from evaluation.instances import fleet_for, parse_fleet

    fi = read_instance(data_dir / "A-n32-k5.vrp")
    assert [fleet_for(fi, parse_fleet(t)) for t in ("file", "none", "3")] == [5, None, 3]
    for bad in ("0", "-1", "2.5", "all"):
        with pytest.raises(ConfigError, match="--fleet must be"):
            parse_fleet(bad)


def test_sdvrp_polish_within_the_fewest_vehicles(data_dir: Path) -> None:
    """SD1 (8 customers, total 600, capacity 100): the policy's routes under a fleet of 6 (the
    mask keeps every SDVRP episode within it), then both split-aware searches with 6 vehicles:
    the polished solution is within the fleet, validated, and no worse than the policy's."""
    fi = read_instance(data_dir / "SD1.vrp")
    fleet = math.ceil(fi.demand.sum() / fi.capacity)
    policy = AttentionModel(small_config("kool-sdvrp20")).eval()
    with torch.no_grad():
        out = policy.decode(fi.to_instances(fleet), "greedy")
    actions = out.actions[0].tolist()
    assert not bool(out.beyond_fleet[0]) and len(actions_to_routes(actions)) <= fleet
    own = fi.cost(actions)
    pol = polish(fi.coords, fi.demand, fi.capacity, True, True, actions, 0.3, fleet=fleet)
    assert len(actions_to_routes(pol.actions)) <= fleet and fi.cost(pol.actions) == pytest.approx(pol.cost)
    assert pol.cost <= own + 1e-9
