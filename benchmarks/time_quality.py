"""The time-quality front: a policy's decodings and its polish against PyVRP from scratch at equal
wall time per instance, one instance at a time and in batches (issue 41, item 6).

    python -m benchmarks.time_quality [--checkpoint pretrained/general-cvrp] [--sizes 100,200]
        [--batches 1,64,1000] [--decode greedy,greedy-aug:8,sample:16] [--polish 0.1,0.5]
        [--pyvrp 0.02,0.05,0.1,0.2,0.5,1,2] [--scored 32] [--workers 2] [--threads 2] [--out FILE]

Instances: generated X-recipe CVRP (`problem.source = uchoa`), `--batches` B of them per size from a
fixed seed. The policy decodes all B at once (B = 1: one at a time, `--scored` instances), with
`--threads` torch threads; its time per instance is the batch's wall time over B. Costs are
compared on the first `--scored` instances of each batch (PyVRP runs on those only, so a front at
B = 1,000 does not cost 1,000 PyVRP runs per budget): the policy's mean cost there, PyVRP's at each
`--pyvrp` time limit, and the polish (PyVRP's search from the augmented policy's routes for each
`--polish` limit). PyVRP is single-threaded, so it runs `--workers` instances at once on the
machine's cores, and its time per instance is the wall time of all scored instances over their
count (the machine's throughput, as the batched policy's is). The polish's time per instance is
the policy's share plus the polish's own, measured the same way. Printed: the machine, then per
size and batch one row per point (method, seconds per instance, mean cost, gap to PyVRP's longest
run), and the points on the front (no other point both faster and better). The
costs are each recomputed by the independent validator (common/vrp/reference.py)."""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from common.machine import describe


def _pyvrp_one(task: tuple[Any, ...]) -> float:
    from common.vrp.reference import solve_pyvrp

    locs, demand, capacity, limit = task
    return solve_pyvrp(locs, demand, capacity, False, False, limit, 0).cost


def _polish_one(task: tuple[Any, ...]) -> float:
    from common.vrp.reference import polish

    locs, demand, capacity, actions, limit = task
    return polish(locs, demand, capacity, False, False, actions, limit, 0).cost


def _timed_map(pool: ProcessPoolExecutor, fn: Any, tasks: list[tuple[Any, ...]]) -> tuple[list[float], float]:
    t0 = time.perf_counter()
    out = list(pool.map(fn, tasks))
    return out, (time.perf_counter() - t0) / len(tasks)


def front(points: list[dict[str, Any]]) -> list[str]:
    """The methods no other point beats on both time and cost (ties on one, better on the other)."""
    return [p["method"] for p in points
            if not any((q["s_per_instance"] <= p["s_per_instance"] and q["mean_cost"] < p["mean_cost"])
                       or (q["s_per_instance"] < p["s_per_instance"] and q["mean_cost"] <= p["mean_cost"])
                       for q in points)]


def one_cell(policy: Any, cfg: Any, n: int, batch: int, args: argparse.Namespace,
             pool: ProcessPoolExecutor) -> dict[str, Any]:
    """Every point of one size and batch size."""
    import torch

    from common.config import ProblemConfig
    from common.model.decoding import get_decoding
    from common.vrp import generate

    problem = ProblemConfig(kind="cvrp", num_customers=n, source="uchoa", route_size=cfg.problem.route_size)
    count = max(batch, args.scored) if batch == 1 else batch
    inst = generate(problem, count, seed=7000 + n)
    scored = min(args.scored, count)
    data = [(inst.locs[i].double().numpy(), inst.demand[i].long().numpy(), int(inst.capacity[i]))
            for i in range(scored)]
    points: list[dict[str, Any]] = []
    aug_actions: list[list[int]] | None = None
    aug_s = 0.0
    for text in args.decode.split(","):
        dec = get_decoding(text)
        with torch.no_grad():
            dec.run(policy, inst.index(slice(0, min(count, batch))), 0)  # a warm-up of this shape
            t0 = time.perf_counter()
            if batch == 1:
                rolls = [dec.run(policy, inst.index(slice(i, i + 1)), 0) for i in range(scored)]
                s_per = (time.perf_counter() - t0) / scored
                costs = [float(r.cost[0]) for r in rolls]
                actions = [[int(a) for a in r.actions[0].tolist()] for r in rolls]
            else:
                roll = dec.run(policy, inst, 0)
                s_per = (time.perf_counter() - t0) / count
                costs = [float(c) for c in roll.cost[:scored]]
                actions = [[int(a) for a in roll.actions[i].tolist()] for i in range(scored)]
        points.append({"method": f"policy {text}", "s_per_instance": s_per, "mean_cost": statistics.fmean(costs)})
        if text.startswith("greedy-aug") or aug_actions is None:
            aug_actions, aug_s = actions, s_per
    assert aug_actions is not None
    for limit in [float(x) for x in args.polish.split(",") if x]:
        costs, s_per = _timed_map(pool, _polish_one, [(*d, a, limit) for d, a in zip(data, aug_actions)])
        points.append({"method": f"polish {limit:g}s", "s_per_instance": aug_s + s_per,
                       "mean_cost": statistics.fmean(costs)})
    for limit in [float(x) for x in args.pyvrp.split(",") if x]:
        costs, s_per = _timed_map(pool, _pyvrp_one, [(*d, limit) for d in data])
        points.append({"method": f"pyvrp {limit:g}s", "s_per_instance": s_per, "mean_cost": statistics.fmean(costs)})
    ref = points[-1]["mean_cost"]
    for p in points:
        p["gap_pct"] = 100 * (p["mean_cost"] - ref) / ref
    return {"n": n, "batch": batch, "instances": count, "scored": scored, "reference": points[-1]["method"],
            "points": points, "front": front(points)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default="pretrained/general-cvrp")
    ap.add_argument("--sizes", default="100,200")
    ap.add_argument("--batches", default="1,64,1000")
    ap.add_argument("--decode", default="greedy,greedy-aug:8,sample:16")
    ap.add_argument("--polish", default="0.1,0.5", help="PyVRP seconds from the augmented policy's routes")
    ap.add_argument("--pyvrp", default="0.02,0.05,0.1,0.2,0.5,1,2", help="PyVRP seconds from scratch; the last "
                    "is the reference of the gaps")
    ap.add_argument("--scored", type=int, default=32, help="instances per batch whose costs are compared")
    ap.add_argument("--workers", type=int, default=2, help="PyVRP runs at once")
    ap.add_argument("--threads", type=int, default=2, help="torch threads of the policy")
    ap.add_argument("--out", default="", help="also write the figures to this JSON file")
    args = ap.parse_args(argv)
    try:
        sizes = [int(x) for x in args.sizes.split(",") if x]
        batches = [int(x) for x in args.batches.split(",") if x]
        limits = [float(x) for x in (args.pyvrp + "," + args.polish).split(",") if x]
    except ValueError:
        sizes, batches, limits = [], [], []
    if not sizes or min(sizes) < 2 or not batches or min(batches) < 1 or not args.pyvrp or min(limits) <= 0 \
            or args.scored < 1 or args.workers < 1 or args.threads < 1:
        print("time_quality.py: --sizes integers >= 2, --batches integers >= 1, --pyvrp (and --polish) times > 0, "
              "--scored, --workers and --threads >= 1", file=sys.stderr)
        return 2
    from common.errors import ConfigError
    from common.model.decoding import get_decoding
    from common.threads import set_threads
    from learner.checkpoint import latest_checkpoint, policy_from_checkpoint

    try:
        for text in args.decode.split(","):
            get_decoding(text)
    except ConfigError as exc:
        print(f"time_quality.py: {exc}", file=sys.stderr)
        return 2
    set_threads(args.threads)
    path = latest_checkpoint(args.checkpoint)
    if path is None:
        print(f"time_quality.py: no checkpoint in {args.checkpoint}", file=sys.stderr)
        return 2
    policy, cfg, _ = policy_from_checkpoint(path, compile_decoder=False)
    machine = describe()
    print(machine, flush=True)
    cells = []
    with ProcessPoolExecutor(args.workers, mp_context=get_context("spawn")) as pool:
        list(pool.map(_pyvrp_one, [(*_tiny(), 0.01)] * args.workers))  # the workers started and warm
        list(pool.map(_polish_one, [(*_tiny(), [1, 2, 0, 3, 4, 5, 0], 0.01)] * args.workers))
        for n in sizes:
            for batch in batches:
                cell = one_cell(policy, cfg, n, batch, args, pool)
                cells.append(cell)
                print(f"n = {n}, batch {batch} ({cell['instances']} instances, {cell['scored']} scored; gaps to "
                      f"{cell['reference']}):", flush=True)
                for p in cell["points"]:
                    mark = "*" if p["method"] in cell["front"] else " "
                    print(f"  {mark} {p['method']:22s} {p['s_per_instance']:9.4f} s/instance  cost "
                          f"{p['mean_cost']:8.4f}  gap {p['gap_pct']:+6.2f} %", flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps({"machine": machine, "args": vars(args), "cells": cells}, indent=1))
    return 0


def _tiny() -> tuple[Any, ...]:
    import numpy as np

    rng = np.random.default_rng(0)
    return rng.random((6, 2)), np.array([0, 1, 2, 1, 2, 1]), 4


if __name__ == "__main__":
    raise SystemExit(main())
