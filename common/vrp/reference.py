"""PyVRP (iterated local search) as a reference solver and as a polish of the policy's routes.

PyVRP has no split delivery. For SDVRP each demand is pre-split into capacity-sized pieces at the
same location (plus a remainder): every PyVRP solution of that CVRP is a feasible SDVRP solution,
so its cost is an upper bound on the SDVRP optimum, not the optimum itself.

`polish` starts PyVRP's search from the policy's own solution and keeps the better of the two
(costs recomputed by the independent validator). For SDVRP the policy's routes are first mapped
onto the same pieces: a customer's full-load pieces become out-and-back trips and its remaining
piece takes the place of the policy's largest delivery to it (its other visits are dropped), so a
route may start over capacity, which PyVRP's penalties repair. The polished routes therefore
split a demand only into capacity-sized loads and one remainder; the policy's other splits are
kept only when the policy's routes win.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pyvrp
from pyvrp.stop import MaxRuntime

from common.vrp.validate import actions_to_routes, check_solution, routes_to_actions


@dataclass
class Reference:
    actions: list[int]
    cost: float
    source: str  # what the cost is, e.g. "pyvrp 2.0s (pre-split demands: SDVRP upper bound)"


@dataclass
class Polished:
    actions: list[int]
    cost: float
    improved: bool  # False: no PyVRP solution beat the policy's, whose routes are kept
    source: str  # which routes these are, e.g. "pyvrp 1s polish of the policy's routes"


def split_pieces(demand: np.ndarray, capacity: int) -> list[tuple[int, int]]:
    """(node, amount) pieces: full capacity loads first, then the remainder, per customer."""
    pieces = []
    for node in range(1, len(demand)):
        d = int(demand[node])
        while d > capacity:
            pieces.append((node, capacity))
            d -= capacity
        if d > 0:
            pieces.append((node, d))
    return pieces


def _pieces(demand: np.ndarray, capacity: int, split: bool) -> list[tuple[int, int]]:
    """PyVRP's clients: one per customer with demand (CVRP), capacity-sized pieces (SDVRP)."""
    if split:
        return split_pieces(demand, capacity)
    return [(i, int(demand[i])) for i in range(1, len(demand)) if demand[i] > 0]


def _model(coords: np.ndarray, pieces: list[tuple[int, int]], capacity: int, round_distances: bool
           ) -> pyvrp.Model:
    # PyVRP works on integer distances: use the file's rounded distances, or a fine scale.
    scale = 1.0 if round_distances else 1e4 / max(1e-12, float(np.ptp(coords, axis=0).max()))
    m = pyvrp.Model()
    nodes = [0] + [p[0] for p in pieces]
    locs = [m.add_location(float(coords[i, 0] * scale), float(coords[i, 1] * scale)) for i in nodes]
    m.add_depot(locs[0])
    m.add_vehicle_type(num_available=len(pieces), capacity=int(capacity))
    for loc, (_, amount) in zip(locs[1:], pieces):
        m.add_client(loc, delivery=int(amount))
    pts = coords[nodes] * scale
    for a, la in enumerate(locs):
        for b, lb in enumerate(locs):
            m.add_edge(la, lb, int(math.floor(math.hypot(*(pts[a] - pts[b])) + 0.5)))
    return m


def _solve(coords: np.ndarray, demand: np.ndarray, capacity: int, split: bool, round_distances: bool,
           time_limit: float, seed: int, start: list[int] | None) -> tuple[list[int], float]:
    """PyVRP's best solution (actions, validated cost), warm-started from `start` actions if given."""
    coords = np.asarray(coords, dtype=float)
    pieces = _pieces(demand, capacity, split)
    m = _model(coords, pieces, capacity, round_distances)
    initial = None
    if start is not None:
        initial = pyvrp.Solution(m.data(), warm_start(start, demand, capacity, pieces))
    res = m.solve(MaxRuntime(time_limit), seed=seed, display=False, collect_stats=False, initial_solution=initial)
    routes = [_route_nodes(route, pieces) for route in res.best.routes()]
    # Full-load trips first, so the validator's greedy delivery rule delivers exactly the pieces.
    routes.sort(key=lambda r: 0 if len(r) == 1 else 1)
    actions = routes_to_actions([r for r in routes if r])
    return actions, check_solution(coords, demand, capacity, actions, split, round_distances)


def solve_pyvrp(coords: np.ndarray, demand: np.ndarray, capacity: int, split: bool,
                round_distances: bool, time_limit: float = 2.0, seed: int = 0) -> Reference:
    """Solve with PyVRP; the returned cost is recomputed by the independent validator."""
    actions, cost = _solve(coords, demand, capacity, split, round_distances, time_limit, seed, None)
    source = f"pyvrp {time_limit:g}s"
    if split:
        source += " (pre-split demands: SDVRP upper bound)"
    return Reference(actions, cost, source)


def polish(coords: np.ndarray, demand: np.ndarray, capacity: int, split: bool, round_distances: bool,
           actions: list[int], time_limit: float, seed: int = 0) -> Polished:
    """PyVRP's search for `time_limit` seconds from the policy's `actions`; the better of the two."""
    own = check_solution(coords, demand, capacity, actions, split, round_distances)
    try:
        found, cost = _solve(coords, demand, capacity, split, round_distances, time_limit, seed, actions)
    except Exception as exc:  # an infeasible PyVRP answer (never seen): keep the policy's routes, say why
        return Polished(list(actions), own, False, f"the policy's routes (pyvrp {time_limit:g}s failed: {exc})")
    if cost < own - 1e-9:
        return Polished(found, cost, True, f"pyvrp {time_limit:g}s polish of the policy's routes")
    return Polished(list(actions), own, False, f"the policy's routes (pyvrp {time_limit:g}s found none shorter)")


def warm_start(actions: list[int], demand: np.ndarray, capacity: int, pieces: list[tuple[int, int]]
               ) -> list[list[int]]:
    """The policy's routes as routes of PyVRP client indices (0-based, `pieces`' order).

    Each visit delivers what the env's rule gives (min of what is left and the load). A customer's
    last piece (its whole demand in CVRP) is placed at its largest delivery; any other piece
    (SDVRP's full loads) becomes a trip of its own; the customer's other visits are dropped."""
    of: dict[int, list[int]] = {}
    for k, (node, _) in enumerate(pieces):
        of.setdefault(node, []).append(k)
    remaining = np.asarray(demand, dtype=float).copy()
    best: dict[int, tuple[float, int, int]] = {}  # customer -> (delivery, route, position)
    routes = actions_to_routes(actions)
    for r, route in enumerate(routes):
        load = float(capacity)
        for p, c in enumerate(route):
            amount = min(remaining[c], load)
            remaining[c] -= amount
            load -= amount
            if c not in best or amount > best[c][0]:
                best[c] = (amount, r, p)
    placed: list[list[int]] = [[] for _ in routes]
    for r, route in enumerate(routes):
        for p, c in enumerate(route):
            if c in of and best[c][1:] == (r, p):
                placed[r].append(of[c][-1])
    extra = [[k] for ks in of.values() for k in ks[:-1]]
    missing = [[of[c][-1]] for c in of if c not in best]  # customers the policy never visited
    return extra + [r for r in placed if r] + missing


def _route_nodes(route: pyvrp.Route, pieces: list[tuple[int, int]]) -> list[int]:
    """Customer nodes of a PyVRP route. Client activity idx is the client's index (0-based, depots excluded)."""
    out: list[int] = []
    for act in route:
        if act.is_client():
            node = pieces[act.idx][0]
            if not out or out[-1] != node:  # two pieces of one customer in a row: one visit
                out.append(node)
    return out
