"""An independent solution checker: recomputes the cost from the instance and checks feasibility.

Plain Python/NumPy on purpose: it shares no code with the torch environment it checks.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from common.errors import InfeasibleSolution


def edge_length(a: np.ndarray, b: np.ndarray, round_distances: bool) -> float:
    d = math.hypot(float(a[0] - b[0]), float(a[1] - b[1]))
    return math.floor(d + 0.5) if round_distances else d


def routes_to_actions(routes: Sequence[Sequence[int]]) -> list[int]:
    """[[3, 1], [2]] -> [3, 1, 0, 2, 0] (internal node indices, 0 = depot)."""
    out: list[int] = []
    for r in routes:
        out.extend(int(c) for c in r)
        out.append(0)
    return out


def actions_to_routes(actions: Sequence[int]) -> list[list[int]]:
    """[3, 1, 0, 2, 0, 0] -> [[3, 1], [2]] (empty trips and padding dropped)."""
    routes: list[list[int]] = []
    cur: list[int] = []
    for a in actions:
        if int(a) == 0:
            if cur:
                routes.append(cur)
            cur = []
        else:
            cur.append(int(a))
    if cur:
        routes.append(cur)
    return routes


def check_solution(
    coords: np.ndarray,
    demand: np.ndarray,
    capacity: float,
    actions: Sequence[int],
    split: bool,
    round_distances: bool = False,
) -> float:
    """Return the tour length of `actions` (depot -> ... -> depot) or raise InfeasibleSolution.

    coords [N, 2], demand [N] (0 at the depot, same units as capacity), actions: node indices.
    Checks: indices in range; no depot-to-depot step while demand remains; no visit to a customer
    with nothing left, with an empty vehicle, or twice in a row; CVRP: no split delivery; at the
    end all demand is served.
    """
    coords = np.asarray(coords, dtype=float)
    remaining = np.asarray(demand, dtype=float).copy()
    n = len(remaining)
    if remaining[0] != 0:
        raise InfeasibleSolution("the depot (node 0) has non-zero demand")
    load = float(capacity)
    cur = 0
    cost = 0.0
    for step, a in enumerate(int(x) for x in actions):
        if not 0 <= a < n:
            raise InfeasibleSolution(f"step {step}: node {a} out of range 0..{n - 1}")
        if a == 0:
            if cur == 0 and remaining.sum() > 0:
                raise InfeasibleSolution(f"step {step}: depot-to-depot step while demand remains")
            load = float(capacity)
        else:
            if a == cur:
                raise InfeasibleSolution(f"step {step}: stays at customer {a}")
            if remaining[a] <= 0:
                raise InfeasibleSolution(f"step {step}: visits customer {a} with no demand left")
            if load <= 0:
                raise InfeasibleSolution(f"step {step}: visits customer {a} with an empty vehicle")
            if not split and remaining[a] > load:
                raise InfeasibleSolution(
                    f"step {step}: customer {a} needs {remaining[a]:g} but only {load:g} is left (no split)"
                )
            delivered = min(remaining[a], load)
            remaining[a] -= delivered
            load -= delivered
        cost += edge_length(coords[cur], coords[a], round_distances)
        cur = a
    cost += edge_length(coords[cur], coords[0], round_distances)
    left = np.nonzero(remaining > 0)[0]
    if len(left):
        raise InfeasibleSolution(f"demand left unserved at customers {left.tolist()[:10]}")
    return cost
