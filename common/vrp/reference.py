"""PyVRP (iterated local search) as a reference solver and as a polish of the policy's routes.

PyVRP has no split delivery. For SDVRP each demand is pre-split into capacity-sized pieces at the
same location (plus a remainder): every PyVRP solution of that CVRP is a feasible SDVRP solution,
so its cost is an upper bound on the SDVRP optimum, not the optimum itself.

`polish` starts PyVRP's search from the policy's own solution and keeps the best it has
(costs recomputed by the independent validator). For SDVRP it runs two searches of the given time:
- on the policy's own pieces (split-aware): each of the policy's deliveries becomes a client at its
  customer's location with that amount, so the warm start is exactly the policy's solution and
  the search may move, reorder and merge the policy's splits (two pieces of a customer on one
  route are one visit) but not make new ones. PyVRP's routes are then written as actions under the
  env's delivery rule (each visit delivers min(left, load)) by `to_actions`: routes turned so that
  their split customers come last, routes without splits first, visits with nothing left to
  deliver dropped, and any demand still unserved added at the ends of routes with load to spare
  (or by trips of its own);
- on capacity-sized pieces (full loads plus one remainder per customer): the policy's routes are
  mapped onto them (a customer's full-load pieces become out-and-back trips, its remaining piece
  takes the place of the policy's largest delivery to it, its other visits are dropped), so a
  route may start over capacity, which PyVRP's penalties repair.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyvrp
import pyvrp.search
from pyvrp.stop import MaxRuntime

from common.vrp.solution import actions_to_routes, check_solution, edge_length, routes_to_actions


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


def problem_data(coords: np.ndarray, pieces: list[tuple[int, int]], capacity: int, round_distances: bool,
                 fleet: int | None = None) -> pyvrp.ProblemData:
    """PyVRP's problem over `pieces` (one client per piece, at its customer's location; the depot
    node 0), with at most `fleet` vehicles (None: one per piece). The distance matrix is built in
    numpy, the same data as `pyvrp.Model` makes from one edge per pair (tests/common/vrp/
    test_polish.py), without its (n + 1)^2 Python calls. PyVRP works on integer distances: the
    file's rounded distances, or a fine scale."""
    scale = 1.0 if round_distances else 1e4 / max(1e-12, float(np.ptp(coords, axis=0).max()))
    nodes = [0] + [p[0] for p in pieces]
    pts = np.asarray(coords, dtype=np.float64)[nodes] * scale
    locations = [pyvrp.Location(float(x), float(y)) for x, y in pts]
    clients = [pyvrp.Client(location=i, delivery=[int(amount)]) for i, (_, amount) in enumerate(pieces, start=1)]
    vehicles = [pyvrp.VehicleType(num_available=len(pieces) if fleet is None else int(fleet),
                                  capacity=[int(capacity)])]
    diff = pts[:, None, :] - pts[None, :, :]
    distance: Any = np.floor(np.hypot(diff[..., 0], diff[..., 1]) + 0.5).astype(np.int64)  # stubs: ndarray[int]
    duration: Any = np.zeros_like(distance)
    return pyvrp.ProblemData(locations, clients, [pyvrp.Depot(location=0)], vehicles, [distance], [duration])


Visit = tuple[int, int]  # (customer node, amount delivered there)


def _search(coords: np.ndarray, pieces: list[tuple[int, int]], capacity: int, round_distances: bool,
            time_limit: float, seed: int, initial: list[list[int]] | None, fleet: int | None = None
            ) -> list[list[Visit]]:
    """PyVRP's best routes over `pieces`, as visits, warm-started from `initial` (routes of piece
    indices) if given; with at most `fleet` vehicles (None: one per piece, unbounded)."""
    data = problem_data(coords, pieces, capacity, round_distances, fleet)
    if initial is not None and fleet is not None:
        initial = merge_routes(initial, pieces, fleet)
    with warnings.catch_warnings():  # PyVRP warns while its penalties rise on a tight fleet; the answer says
        warnings.simplefilter("ignore")
        # the start's local search outside `time_limit`, as PyVRP's for the start it makes is
        start = None if initial is None else local_optimum(data, pyvrp.Solution(data, initial), seed)
        res = pyvrp.solve(data, MaxRuntime(time_limit), seed=seed, display=False, collect_stats=False,
                          initial_solution=start)
    if not res.best.is_feasible():
        what = f" with {fleet} vehicles" if fleet is not None else ""
        raise RuntimeError(f"no feasible solution{what} found in {time_limit:g}s")
    return [r for r in (_route_visits(route, pieces) for route in res.best.routes()) if r]


def local_optimum(data: pyvrp.ProblemData, start: pyvrp.Solution, seed: int) -> pyvrp.Solution:
    """`start` after PyVRP's own exhaustive local search, as PyVRP treats the random start it makes
    when given none (pyvrp.solve; its iterations then search only around each perturbation, so a
    warm start they are given as it is keeps whatever they do not reach). On generated X-recipe
    instances of 200 customers (18, greedy-aug:8 routes of general-cvrp, PyVRP 0.14, equal
    iterations): the warm start as it was -0.07 / +0.17 / -0.09 % against the cold start at 100 /
    500 / 3,000 iterations, after this search -0.50 / -0.20 / -0.11 % (docs/results/quality.md)."""
    params = pyvrp.SolveParams()
    ls = pyvrp.search.LocalSearch(data, pyvrp.RandomNumberGenerator(seed=seed),
                                  pyvrp.search.compute_neighbours(data, params.neighbourhood),
                                  pyvrp.search.PerturbationManager(params.perturbation))
    for op in params.operators:
        if op.supports(data):
            ls.add_operator(op(data))
    penalties = pyvrp.PenaltyManager(params.penalty.midpoint_penalties(data), params.penalty)
    return ls(start, penalties.max_cost_evaluator(), exhaustive=True)


def merge_routes(routes: list[list[int]], pieces: list[tuple[int, int]], fleet: int) -> list[list[int]]:
    """At most `fleet` routes (of piece indices): the lightest route appended to the next lightest
    until there are few enough. The result may exceed the capacity: a warm start PyVRP's penalties
    repair (PyVRP takes no start with more routes than vehicles)."""
    out = [list(r) for r in routes]
    while len(out) > max(1, fleet):
        out.sort(key=lambda r: sum(pieces[k][1] for k in r))
        lightest = out.pop(0)
        out[0] = out[0] + lightest
    return out


def _solve(coords: np.ndarray, demand: np.ndarray, capacity: int, split: bool, round_distances: bool,
           time_limit: float, seed: int, start: list[int] | None, fleet: int | None = None
           ) -> tuple[list[int], float]:
    """PyVRP's best solution on one client per customer (CVRP) or capacity-sized pieces (SDVRP),
    warm-started from `start` actions if given, `fleet` vehicles at most: (actions, validated cost)."""
    coords = np.asarray(coords, dtype=float)
    pieces = _pieces(demand, capacity, split)
    initial = None if start is None else warm_start(start, demand, capacity, pieces)
    routes = [[c for c, _ in r]
              for r in _search(coords, pieces, capacity, round_distances, time_limit, seed, initial, fleet)]
    # Full-load trips first, so the validator's greedy delivery rule delivers exactly the pieces.
    routes.sort(key=lambda r: 0 if len(r) == 1 else 1)
    actions = routes_to_actions(routes)
    return actions, check_solution(coords, demand, capacity, actions, split, round_distances)


def _solve_own_pieces(coords: np.ndarray, demand: np.ndarray, capacity: int, round_distances: bool,
                      time_limit: float, seed: int, start: list[int], fleet: int | None = None
                      ) -> tuple[list[int], float]:
    """The split-aware SDVRP search: PyVRP on the policy's own deliveries (`own_pieces`)."""
    coords = np.asarray(coords, dtype=float)
    pieces, initial = own_pieces(start, demand, capacity)
    routes = _search(coords, pieces, capacity, round_distances, time_limit, seed, initial, fleet)
    actions = to_actions(routes, coords, demand, capacity, round_distances)
    return actions, check_solution(coords, demand, capacity, actions, True, round_distances)


def _delivered(routes: list[list[int]], demand: np.ndarray, capacity: int) -> list[list[float]]:
    """What each visit of `routes` delivers under the env's rule (min of what is left and the load)."""
    remaining = np.asarray(demand, dtype=float).copy()
    out = []
    for route in routes:
        load, amounts = float(capacity), []
        for c in route:
            amount = min(remaining[c], load)
            remaining[c] -= amount
            load -= amount
            amounts.append(amount)
        out.append(amounts)
    return out


def own_pieces(actions: list[int], demand: np.ndarray, capacity: int
               ) -> tuple[list[tuple[int, int]], list[list[int]]]:
    """The policy's deliveries under the env's rule as (node, amount) pieces, and its routes as
    routes of piece indices (in visit order: the warm start that is the policy's solution)."""
    pieces: list[tuple[int, int]] = []
    routes: list[list[int]] = []
    policy = actions_to_routes(actions)
    for route, amounts in zip(policy, _delivered(policy, demand, capacity)):
        ks = []
        for c, amount in zip(route, amounts):
            if amount > 0:
                ks.append(len(pieces))
                pieces.append((c, int(round(amount))))
        if ks:
            routes.append(ks)
    return pieces, routes


def to_actions(routes: list[list[Visit]], coords: np.ndarray, demand: np.ndarray, capacity: int,
               round_distances: bool) -> list[int]:
    """Routes planned as visits (customer, amount; amounts summing to each demand, each route
    within the capacity) as actions under the env's rule: each visit delivers min(left, load).

    Under that rule every visit but a customer's last delivers less than the customer has left,
    so it must empty the vehicle: it ends a full route. Each split customer with k visits thus
    needs k - 1 full routes that end at it: matched (augmenting paths) among the full routes whose
    first or last visit it is, the route turned to end there (a turned route costs the same); the
    routes then go in an order where those come before the customer's other visit (topological,
    a cycle broken at the route with the fewest unmet predecessors). The rule then reproduces
    the plan exactly where this succeeds; elsewhere visits with nothing left are dropped and
    demand left unserved goes to the ends of later routes with load to spare (or to trips of
    its own), which may cost more: the caller compares costs."""
    remaining = np.asarray(demand, dtype=float).copy()
    out: list[list[int]] = []
    spare: list[float] = []
    for r in _arrange(routes, capacity):
        load, kept = float(capacity), []
        for c, _ in r:
            if remaining[c] > 0 and load > 0:
                amount = min(remaining[c], load)
                remaining[c] -= amount
                load -= amount
                kept.append(c)
        if kept:
            out.append(kept)
            spare.append(load)

    def d(a: int, b: int) -> float:
        return edge_length(coords[a], coords[b], round_distances)

    # What the rule left unserved goes at the end of a route with load to spare that comes after
    # the customer's last visit (so it finds exactly its leftover there), else on a trip of its own.
    for c in np.nonzero(remaining > 0)[0].tolist():
        after = max((k for k, r in enumerate(out) if c in r), default=0)
        while remaining[c] > 0:
            fits = [k for k in range(after, len(out)) if spare[k] > 0 and out[k][-1] != c]
            if fits:
                k = min(fits, key=lambda k: d(out[k][-1], c) + d(c, 0) - d(out[k][-1], 0))
                out[k].append(c)
            else:
                k = len(out)
                out.append([c])
                spare.append(float(capacity))
            amount = min(remaining[c], spare[k])
            remaining[c] -= amount
            spare[k] -= amount
    return routes_to_actions(out)


def _arrange(routes: list[list[Visit]], capacity: int) -> list[list[Visit]]:
    """The routes turned and ordered for the env's rule (see `to_actions`)."""
    visits: dict[int, list[int]] = {}
    for i, r in enumerate(routes):
        for c, _ in r:
            visits.setdefault(c, []).append(i)
    need = {c: len(rs) - 1 for c, rs in visits.items() if len(rs) > 1}
    full = [sum(a for _, a in r) >= capacity for r in routes]
    ends = {i: [x for x in dict.fromkeys((r[0][0], r[-1][0])) if x in need] for i, r in enumerate(routes) if full[i]}
    end_at = _match_ends(ends, need)
    turned = [r[::-1] if i in end_at and r[-1][0] != end_at[i] else r for i, r in enumerate(routes)]
    before: dict[int, set[int]] = {i: set() for i in range(len(routes))}  # route -> routes that must precede it
    for i, c in end_at.items():
        for j in visits[c]:
            if j != i and end_at.get(j) != c:
                before[j].add(i)
    return [turned[i] for i in _topological(before)]


def _match_ends(ends: dict[int, list[int]], need: dict[int, int]) -> dict[int, int]:
    """A maximum assignment of routes to customers (route i to one of `ends[i]`, customer c to at
    most `need[c]` routes) by augmenting paths: route -> the customer it ends at."""
    of: dict[int, list[int]] = {c: [] for c in need}  # customer -> routes assigned to it
    end_at: dict[int, int] = {}

    def place(i: int, seen: set[int]) -> bool:
        for c in ends[i]:
            if c in seen:
                continue
            seen.add(c)
            if len(of[c]) < need[c]:
                of[c].append(i)
                end_at[i] = c
                return True
            for j in list(of[c]):  # move a route already at c to another of its ends
                of[c].remove(j)
                if place(j, seen):
                    of[c].append(i)
                    end_at[i] = c
                    return True
                of[c].append(j)
                end_at[j] = c
        return False

    for i in ends:
        place(i, set())
    return end_at


def _topological(before: dict[int, set[int]]) -> list[int]:
    """The routes in an order that puts each after the routes in its `before` set, where there
    is one; a cycle is broken at the route with the fewest predecessors not yet placed."""
    left = {i: set(b) for i, b in before.items()}
    order: list[int] = []
    while left:
        i = min(left, key=lambda i: (len(left[i]), i))
        order.append(i)
        del left[i]
        for b in left.values():
            b.discard(i)
    return order


def solve_pyvrp(coords: np.ndarray, demand: np.ndarray, capacity: int, split: bool,
                round_distances: bool, time_limit: float = 2.0, seed: int = 0, fleet: int | None = None
                ) -> Reference:
    """Solve with PyVRP (at most `fleet` vehicles; None: unbounded); the returned cost is
    recomputed by the independent validator."""
    actions, cost = _solve(coords, demand, capacity, split, round_distances, time_limit, seed, None, fleet)
    source = f"pyvrp {time_limit:g}s"
    if fleet is not None:
        source += f" with {fleet} vehicles"
    if split:
        source += " (pre-split demands: SDVRP upper bound)"
    return Reference(actions, cost, source)


def num_routes(actions: list[int]) -> int:
    return len(actions_to_routes(actions))


def polish(coords: np.ndarray, demand: np.ndarray, capacity: int, split: bool, round_distances: bool,
           actions: list[int], time_limit: float, seed: int = 0, fleet: int | None = None) -> Polished:
    """PyVRP's search for `time_limit` seconds from the policy's `actions` (SDVRP: two searches,
    on the policy's own pieces and on capacity-sized ones); the best of the policy's and theirs.

    With a `fleet`, PyVRP has that many vehicles (a start with more routes is merged down to them,
    `merge_routes`) and a solution within the fleet beats any beyond it, whatever their costs; the
    policy's routes are kept (and say so) when it is beyond the fleet and no search found one within."""
    def key(found: list[int], cost: float) -> tuple[bool, float]:
        return (fleet is not None and num_routes(found) > fleet, cost)

    own = check_solution(coords, demand, capacity, actions, split, round_distances)
    best = Polished(list(actions), own, False, f"the policy's routes (pyvrp {time_limit:g}s found none shorter)")
    best_key = key(actions, own)
    if best_key[0]:
        best.source = (f"the policy's routes with {num_routes(actions)} vehicles of {fleet} "
                       f"(pyvrp {time_limit:g}s found none within the fleet)")

    def pieces_search() -> tuple[list[int], float]:
        return _solve(coords, demand, capacity, split, round_distances, time_limit, seed, actions, fleet)

    def own_search() -> tuple[list[int], float]:
        return _solve_own_pieces(coords, demand, capacity, round_distances, time_limit, seed, actions, fleet)

    searches = ([(" on the policy's own pieces", own_search), (" on capacity-sized pieces", pieces_search)]
                if split else [("", pieces_search)])
    failed = []
    within = "" if fleet is None else f" with {fleet} vehicles"
    for what, search in searches:
        try:
            found, cost = search()
        except Exception as exc:  # an infeasible PyVRP answer (a tight fleet): keep what we have, say why
            failed.append(f"pyvrp {time_limit:g}s{what} failed: {exc}")
            continue
        k = key(found, cost)
        if (k[0], k[1] + 1e-9) < best_key:
            best = Polished(found, cost, True, f"pyvrp {time_limit:g}s polish{what} of the policy's routes{within}")
            best_key = k
    if failed and not best.improved:
        best.source = f"{best.source.partition(' (')[0]} ({'; '.join(failed)})"
    return best


def warm_start(actions: list[int], demand: np.ndarray, capacity: int, pieces: list[tuple[int, int]]
               ) -> list[list[int]]:
    """The policy's routes as routes of PyVRP client indices (0-based, `pieces`' order).

    Each visit delivers what the env's rule gives (min of what is left and the load). A customer's
    last piece (its whole demand in CVRP) is placed at its largest delivery; any other piece
    (SDVRP's full loads) becomes a trip of its own; the customer's other visits are dropped."""
    of: dict[int, list[int]] = {}
    for k, (node, _) in enumerate(pieces):
        of.setdefault(node, []).append(k)
    best: dict[int, tuple[float, int, int]] = {}  # customer -> (delivery, route, position)
    routes = actions_to_routes(actions)
    for r, (route, amounts) in enumerate(zip(routes, _delivered(routes, demand, capacity))):
        for p, (c, amount) in enumerate(zip(route, amounts)):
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


def _route_visits(route: pyvrp.Route, pieces: list[tuple[int, int]]) -> list[Visit]:
    """A PyVRP route's visits; two pieces of one customer in a row are one visit. Client activity
    idx is the client's index (0-based, depots excluded)."""
    out: list[Visit] = []
    for act in route:
        if act.is_client():
            node, amount = pieces[act.idx]
            if out and out[-1][0] == node:
                out[-1] = (node, out[-1][1] + amount)
            else:
                out.append((node, amount))
    return out
