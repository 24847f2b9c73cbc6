"""The PyVRP polish: the policy's routes as PyVRP's warm start, never worse than them, never
better than a brute-force optimum, and valid for the independent validator."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import pyvrp

from common.vrp.files import read_instance
from common.vrp.reference import _model, _pieces, polish, warm_start
from common.vrp.validate import actions_to_routes, check_solution, routes_to_actions
from tests.common.vrp.test_bruteforce import cvrp_optimum, sdvrp_optimum, tiny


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
    sol = pyvrp.Solution(_model(fi.coords, pieces, fi.capacity, True).data(),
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
