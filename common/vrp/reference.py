"""Reference solutions from PyVRP (hybrid genetic search) under a stated time limit.

PyVRP has no split delivery. For SDVRP each demand is pre-split into capacity-sized pieces at the
same location (plus a remainder): every PyVRP solution of that CVRP is a feasible SDVRP solution,
so its cost is an upper bound on the SDVRP optimum, not the optimum itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pyvrp
from pyvrp.stop import MaxRuntime

from common.vrp.validate import check_solution, routes_to_actions


@dataclass
class Reference:
    actions: list[int]
    cost: float
    source: str  # what the cost is, e.g. "pyvrp 2.0s (pre-split demands: SDVRP upper bound)"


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


def solve_pyvrp(coords: np.ndarray, demand: np.ndarray, capacity: int, split: bool,
                round_distances: bool, time_limit: float = 2.0, seed: int = 0) -> Reference:
    """Solve with PyVRP; the returned cost is recomputed by the independent validator."""
    coords = np.asarray(coords, dtype=float)
    # PyVRP works on integer distances: use the file's rounded distances, or a fine scale.
    scale = 1.0 if round_distances else 1e4 / max(1e-12, float(np.ptp(coords, axis=0).max()))
    pieces = split_pieces(demand, capacity) if split else [(i, int(demand[i])) for i in range(1, len(demand))]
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
            d = math.hypot(*(pts[a] - pts[b]))
            m.add_edge(la, lb, int(math.floor(d + 0.5)))
    res = m.solve(MaxRuntime(time_limit), seed=seed, display=False, collect_stats=False)
    routes = [_route_nodes(route, pieces) for route in res.best.routes()]
    # Full-load trips first, so the validator's greedy delivery rule delivers exactly the pieces.
    routes.sort(key=lambda r: 0 if len(r) == 1 else 1)
    actions = routes_to_actions([r for r in routes if r])
    cost = check_solution(coords, demand, capacity, actions, split, round_distances)
    source = f"pyvrp {time_limit:g}s"
    if split:
        source += " (pre-split demands: SDVRP upper bound)"
    return Reference(actions, cost, source)


def _route_nodes(route: pyvrp.Route, pieces: list[tuple[int, int]]) -> list[int]:
    """Customer nodes of a PyVRP route. Client activity idx is the client's index (0-based, depots excluded)."""
    out = []
    for act in route:
        if act.is_client():
            out.append(pieces[act.idx][0])
    return out
