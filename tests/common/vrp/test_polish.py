"""The PyVRP polish: the policy's routes as PyVRP's warm start, never worse than them, never
better than a brute-force optimum, and valid for the independent validator."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import pyvrp

from common.vrp.files import read_instance
from common.vrp.reference import (
    _pieces,
    local_optimum,
    own_pieces,
    polish,
    problem_data,
    split_pieces,
    to_actions,
    warm_start,
)
from common.vrp.solution import actions_to_routes, check_solution, routes_to_actions
from tests.helpers import cvrp_optimum, sdvrp_optimum, tiny


def lonely(demand: np.ndarray, capacity: int) -> list[int]:
    """A poor but valid solution: each customer served by out-and-back trips of its own."""
    return [a for i in range(1, len(demand)) for a in [i, 0] * -(-int(demand[i]) // capacity)]


def test_cvrp_warm_start_is_the_policys_solution(data_dir: Path) -> None:
    """On a rounded CVRPLIB instance PyVRP's distance of the warm start equals the validator's cost."""
    fi = read_instance(data_dir / "A-n32-k5.vrp")
    rng = np.random.default_rng(0)
    order = rng.permutation(np.arange(1, len(fi.demand))).tolist()
    routes, cur, load = [], [], 0
    for c in order:  # a random giant tour cut where the capacity runs out
        if load + fi.demand[c] > fi.capacity:
            routes.append(cur)
            cur, load = [], 0
        cur.append(c)
        load += int(fi.demand[c])
    routes.append(cur)
    actions = routes_to_actions(routes)
    pieces = _pieces(fi.demand, fi.capacity, False)
    sol = pyvrp.Solution(problem_data(fi.coords, pieces, fi.capacity, True),
                         warm_start(actions, fi.demand, fi.capacity, pieces))
    assert sol.is_feasible() and sol.distance() == fi.cost(actions)
    pol = polish(fi.coords, fi.demand, fi.capacity, False, True, actions, 0.3)
    assert pol.improved and pol.cost < fi.cost(actions) and pol.cost == fi.cost(pol.actions)
    ref = check_solution(fi.coords, fi.demand, fi.capacity, pol.actions, False, True)
    assert ref == pol.cost >= 784  # A-n32-k5's optimum


@pytest.mark.parametrize("seed", range(3))
def test_cvrp_polish_reaches_the_brute_force_optimum(seed: int) -> None:
    c, d = tiny(seed, 6, 10, 6)
    opt, _ = cvrp_optimum(c, d, 10)
    start = lonely(d, 10)
    pol = polish(c, d, 10, False, False, start, 0.2, seed)
    assert pol.cost == pytest.approx(check_solution(c, d, 10, pol.actions, False))
    assert opt - 1e-9 <= pol.cost <= opt * (1 + 1e-3)  # PyVRP's integer distances: 1e-4 of the span
    assert pol.improved == (pol.cost < check_solution(c, d, 10, start, False))


@pytest.mark.parametrize("seed", range(3))
def test_sdvrp_polish_is_valid_and_never_worse(seed: int) -> None:
    """Demands above the capacity: the warm start maps a split solution onto pieces; the polished
    routes are valid for the env's delivery rule and lie between the optimum and the start."""
    c, d = tiny(seed, 4, 10, 14)
    opt = sdvrp_optimum(c, d, 10)
    # a split start: one giant tour, refilling at the depot whenever the vehicle is empty
    start, rem, load = [], d.astype(float).copy(), 10.0
    for node in range(1, len(d)):
        while rem[node] > 0:
            if load == 0:
                start.append(0)
                load = 10.0
            start.append(node)
            x = min(rem[node], load)
            rem[node] -= x
            load -= x
    start.append(0)
    own = check_solution(c, d, 10, start, True)
    pieces = _pieces(d, 10, True)
    routes = warm_start(start, d, 10, pieces)
    assert sorted(k for r in routes for k in r) == list(range(len(pieces)))  # every piece once
    pol = polish(c, d, 10, True, False, start, 0.2, seed)
    assert check_solution(c, d, 10, pol.actions, True) == pytest.approx(pol.cost)
    assert opt - 1e-9 <= pol.cost <= own + 1e-9
    if not pol.improved:
        assert pol.actions == start and "policy's routes" in pol.source


def test_pieces_of_one_customer_in_a_row_are_one_visit() -> None:
    """A customer of demand 3 x capacity + 2 gets 3 full trips and one trip with its remainder."""
    c = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    d = np.array([0, 32, 4])
    pol = polish(c, d, 10, True, False, lonely(d, 10), 0.1)
    routes = actions_to_routes(pol.actions)
    assert sum(r.count(1) for r in routes) == 4 and all(r.count(1) <= 1 for r in routes)
    assert pol.cost == pytest.approx(check_solution(c, d, 10, pol.actions, True))


def chopped(order: list[int], d: np.ndarray, cap: int) -> list[int]:
    """A split solution: one tour through `order`, back to the depot whenever the vehicle is empty."""
    start, rem, load = [], d.astype(float).copy(), float(cap)
    for node in order:
        while rem[node] > 0:
            if load == 0:
                start.append(0)
                load = float(cap)
            start.append(node)
            x = min(rem[node], load)
            rem[node] -= x
            load -= x
    start.append(0)
    return start


def split_rich(seed: int, n: int = 5, cap: int = 9) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Demands of 5-7 for a capacity of 9 (splits pay) and a chopped tour in a random order."""
    rng = np.random.default_rng(seed)
    c = rng.random((n + 1, 2))
    d = rng.integers(5, 8, n + 1)
    d[0] = 0
    return c, d, chopped(rng.permutation(np.arange(1, n + 1)).tolist(), d, cap)


@pytest.mark.parametrize("seed", range(40))
def test_the_policys_own_plan_turned_and_shuffled_is_rewritten_at_its_own_cost(seed: int) -> None:
    """The env's rule fixes what each visit delivers; a plan's routes given in any order and
    direction are put back into one the rule reproduces (same visits, same cost)."""
    c, d, start = split_rich(seed, n=4 + seed % 5)
    pieces, routes = own_pieces(start, d, 9)
    assert all(sum(a for cu, a in pieces if cu == i) == d[i] for i in range(1, len(d)))
    plan = [[pieces[k] for k in r] for r in routes]
    rng = np.random.default_rng(seed)
    rng.shuffle(plan)
    plan = [r[::-1] if rng.random() < 0.5 else r for r in plan]
    actions = to_actions(plan, c, d, 9, False)
    assert check_solution(c, d, 9, actions, True) == pytest.approx(check_solution(c, d, 9, start, True), abs=1e-12)


@pytest.mark.parametrize("seed", range(20))
def test_any_feasible_plan_becomes_valid_actions(seed: int) -> None:
    """Random splits packed into random routes (no order the rule reproduces need exist): the
    actions are valid, deliver everything and visit only the plan's customers."""
    rng = np.random.default_rng(100 + seed)
    n, cap = 6, 10
    c = rng.random((n + 1, 2))
    d = rng.integers(1, 16, n + 1)
    d[0] = 0
    parts = []
    for i in range(1, n + 1):
        cuts = sorted(rng.choice(np.arange(1, d[i]), size=min(int(d[i]) - 1, rng.integers(0, 3)), replace=False)) \
            if d[i] > 1 else []
        parts += [(i, int(b - a)) for a, b in zip([0, *cuts], [*cuts, int(d[i])])]
    rng.shuffle(parts)
    plan: list[list[tuple[int, int]]] = []
    for piece in parts:  # first fit, routes in random order
        for r in plan:
            if sum(a for _, a in r) + piece[1] <= cap and r[-1][0] != piece[0]:
                r.append(piece)
                break
        else:
            plan.append([piece])
    actions = to_actions(plan, c, d, cap, False)
    check_solution(c, d, cap, actions, True)  # raises if infeasible
    assert set(actions) - {0} == set(range(1, n + 1))


@pytest.mark.parametrize("seed", [0, 1, 3])
def test_split_aware_polish_goes_below_what_unsplit_pieces_can_reach(seed: int) -> None:
    """With demands of 5-7 and a capacity of 9 the capacity-sized pieces are whole demands, so
    that search cannot beat the CVRP optimum; the search on the policy's own pieces can."""
    c, d, start = split_rich(seed)
    cvrp, _ = cvrp_optimum(c, d, 9)
    opt = sdvrp_optimum(c, d, 9)
    assert opt < cvrp - 1e-6  # splits pay here
    pol = polish(c, d, 9, True, False, start, 0.2, seed)
    assert pol.improved and "own pieces" in pol.source
    assert opt - 1e-9 <= pol.cost < cvrp - 1e-6
    assert check_solution(c, d, 9, pol.actions, True) == pytest.approx(pol.cost)


def test_the_polish_starts_from_pyvrps_local_optimum_of_the_policys_routes() -> None:
    """PyVRP's iterations search only around each perturbation, so a warm start given as it is
    keeps what they do not reach; the polish first takes the routes to a local optimum of PyVRP's
    own exhaustive search (as PyVRP does its random start). With no time left after it, the polish
    is that local optimum, far below the start, and never above it."""
    c, d = tiny(7, 60, 20, 9)
    start = lonely(d, 20)
    pieces = _pieces(d, 20, False)
    data = problem_data(c, pieces, 20, False)
    optimum = local_optimum(data, pyvrp.Solution(data, warm_start(start, d, 20, pieces)), 0)
    assert optimum.is_feasible()
    best = check_solution(c, d, 20, routes_to_actions([[pieces[a.idx][0] for a in r if a.is_client()]
                                                       for r in optimum.routes()]), False)
    pol = polish(c, d, 20, False, False, start, 1e-9)
    assert pol.improved and pol.cost <= best + 1e-9
    assert best < 0.6 * check_solution(c, d, 20, start, False)


def _model_reference(coords: np.ndarray, pieces: list[tuple[int, int]], capacity: int, round_distances: bool,
                     fleet: int | None) -> pyvrp.ProblemData:
    """The problem as `pyvrp.Model` builds it, one location, client and edge at a time."""
    import math

    scale = 1.0 if round_distances else 1e4 / max(1e-12, float(np.ptp(coords, axis=0).max()))
    m = pyvrp.Model()
    nodes = [0] + [p[0] for p in pieces]
    locs = [m.add_location(float(coords[i, 0] * scale), float(coords[i, 1] * scale)) for i in nodes]
    m.add_depot(locs[0])
    m.add_vehicle_type(num_available=len(pieces) if fleet is None else fleet, capacity=capacity)
    for loc, (_, amount) in zip(locs[1:], pieces):
        m.add_client(loc, delivery=amount)
    for la in locs:
        for lb in locs:
            m.add_edge(la, lb, int(math.floor(math.hypot(la.x - lb.x, la.y - lb.y) + 0.5)))
    return m.data()


@pytest.mark.parametrize("case", ["A-n32-k5", "tiny-cvrp", "tiny-sdvrp-fleet"])
def test_problem_data_is_what_pyvrp_model_builds(case: str, data_dir: Path) -> None:
    """The numpy-built problem equals pyvrp.Model's, field by field, and PyVRP solves both alike."""
    from pyvrp.stop import MaxIterations

    if case == "A-n32-k5":
        fi = read_instance(data_dir / "A-n32-k5.vrp")
        coords, demand, cap, rounded, fleet = fi.coords, fi.demand, fi.capacity, True, None
        pieces = _pieces(demand, cap, False)
    else:
        coords, demand = tiny(11, 25, 20, 30)
        cap, rounded = 20, False
        split = case == "tiny-sdvrp-fleet"
        pieces = split_pieces(demand, cap) if split else _pieces(demand, cap, False)
        fleet = int(np.ceil(demand.sum() / cap)) + 1 if split else None
    ours, ref = problem_data(coords, pieces, cap, rounded, fleet), _model_reference(coords, pieces, cap, rounded, fleet)
    assert ours.num_locations == ref.num_locations == len(pieces) + 1 and ours.num_depots == ref.num_depots == 1
    assert ours.num_clients == ref.num_clients == len(pieces)
    assert np.array_equal(ours.distance_matrix(0), ref.distance_matrix(0))
    assert np.array_equal(ours.duration_matrix(0), ref.duration_matrix(0))
    assert ours.distance_matrix(0).max() > 0
    for a, b in zip(ours.clients(), ref.clients()):
        assert (a.location, list(a.delivery), list(a.pickup), a.required) == (b.location, list(b.delivery),
                                                                              list(b.pickup), b.required)
    (va,), (vb,) = ours.vehicle_types(), ref.vehicle_types()
    assert (va.num_available, list(va.capacity)) == (vb.num_available, list(vb.capacity))
    got = [pyvrp.solve(d, MaxIterations(150), seed=3, display=False, collect_stats=False).best for d in (ours, ref)]
    assert [[a.idx for a in r if a.is_client()] for r in got[0].routes()] == \
        [[a.idx for a in r if a.is_client()] for r in got[1].routes()]
    assert got[0].distance() == got[1].distance()
