"""PyVRP from the policy's routes against PyVRP from scratch at equal iterations: the warm start as
it is given, and after PyVRP's own exhaustive local search (`common.vrp.reference.local_optimum`,
what the polish does since 2026-12-23).

    python -m benchmarks.warm_start [--checkpoint pretrained/general-cvrp] [--n 200] [--count 18]
        [--iterations 100,500,3000] [--decode greedy-aug:8]

Generated X-recipe CVRP instances (`problem.source = uchoa`, seed 7000 + n), the policy's routes
by `--decode`, PyVRP's iterated local search with seed 0 stopped after each `--iterations` count
(deterministic: the figures do not depend on the machine or its load). Printed per iteration
count: the mean cost of each start and its mean gap to the cold start at the same iterations;
every cost recomputed by the independent validator."""

from __future__ import annotations

import argparse
import statistics
import sys
import warnings
from typing import Any

from common.machine import describe


def routes_cost(sol: Any, pieces: list[tuple[int, int]], coords: Any, demand: Any, capacity: int) -> float:
    from common.vrp.reference import _route_visits
    from common.vrp.solution import check_solution, routes_to_actions

    routes = [[c for c, _ in r] for r in (_route_visits(route, pieces) for route in sol.routes()) if r]
    return check_solution(coords, demand, capacity, routes_to_actions(routes), False, False)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default="pretrained/general-cvrp")
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--count", type=int, default=18)
    ap.add_argument("--iterations", default="100,500,3000")
    ap.add_argument("--decode", default="greedy-aug:8")
    args = ap.parse_args(argv)
    try:
        iterations = [int(x) for x in args.iterations.split(",") if x]
    except ValueError:
        iterations = []
    if args.n < 2 or args.count < 1 or not iterations or min(iterations) < 1:
        print("warm_start.py: --n >= 2, --count >= 1, --iterations positive integers", file=sys.stderr)
        return 2
    import pyvrp
    import torch
    from pyvrp.stop import MaxIterations

    from common.config import ProblemConfig
    from common.model.decoding import get_decoding
    from common.threads import set_threads
    from common.vrp import generate
    from common.vrp.reference import _pieces, local_optimum, problem_data, warm_start
    from common.vrp.solution import check_solution
    from learner.checkpoint import latest_checkpoint, policy_from_checkpoint

    set_threads(1)
    print(describe(), flush=True)
    path = latest_checkpoint(args.checkpoint)
    if path is None:
        print(f"warm_start.py: no checkpoint in {args.checkpoint}", file=sys.stderr)
        return 2
    policy, cfg, _ = policy_from_checkpoint(path, compile_decoder=False)
    problem = ProblemConfig(kind="cvrp", num_customers=args.n, source="uchoa", route_size=cfg.problem.route_size)
    inst = generate(problem, args.count, seed=7000 + args.n)
    with torch.no_grad():
        roll = get_decoding(args.decode).run(policy, inst, 0)
    kinds = ("cold", "as given", "after local search")
    res: dict[int, dict[str, list[float]]] = {it: {k: [] for k in kinds} for it in iterations}
    own, optimum_costs = [], []
    for i in range(args.count):
        coords, demand, cap = inst.locs[i].double().numpy(), inst.demand[i].long().numpy(), int(inst.capacity[i])
        actions = [int(a) for a in roll.actions[i].tolist()]
        own.append(check_solution(coords, demand, cap, actions, False, False))
        pieces = _pieces(demand, cap, False)
        data = problem_data(coords, pieces, cap, False)
        start = pyvrp.Solution(data, warm_start(actions, demand, cap, pieces))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            optimum = local_optimum(data, start, 0)
            optimum_costs.append(routes_cost(optimum, pieces, coords, demand, cap))
            for it in iterations:
                for kind, init in zip(kinds, (None, start, optimum)):
                    r = pyvrp.solve(data, MaxIterations(it), seed=0, collect_stats=False, initial_solution=init)
                    res[it][kind].append(routes_cost(r.best, pieces, coords, demand, cap))
    print(f"n = {args.n}, {args.count} instances, {args.decode} of {args.checkpoint}: the policy's routes mean "
          f"{statistics.fmean(own):.4f}, their local optimum {statistics.fmean(optimum_costs):.4f}")
    for it in iterations:
        cold = res[it]["cold"]
        def gap(v: list[float], cold: list[float] = cold) -> float:
            return 100 * statistics.fmean((a - b) / b for a, b in zip(v, cold))

        parts = [f"{k} {statistics.fmean(v):.4f} ({gap(v):+.2f} %)" for k, v in res[it].items()]
        extra = [f"{name} {gap(v):+.2f} %" for name, v in (("the policy's routes", own),
                                                          ("their local optimum", optimum_costs))]
        print(f"  {it:6d} iterations: " + "; ".join(parts + extra), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
