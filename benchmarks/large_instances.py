"""Large instances: a policy's decoding of generated X-recipe CVRP instances of n = 100 .. 1,000
customers, one at a time, its time per instance and the process's peak memory, and its gap to
PyVRP at a fixed time (issue 41, item 5).

    python -m benchmarks.large_instances [--checkpoint pretrained/general-cvrp] [--sizes 100,200,500,1000]
        [--count 3] [--decode greedy,greedy-aug:8] [--pyvrp 2] [--threads 2]

Each size runs in a fresh process (the peak resident memory, VmHWM, is that size's alone). The
instances are `problem.source = uchoa` (the X recipe's depot, customer and demand types, route
sizes by the recipe), normalised as a file is, from a fixed seed per size. Printed per size and
decoding: the median seconds per instance (decoding only, after one warm-up instance), the
peak RSS of the process in MB, the mean cost, and the mean gap to PyVRP run `--pyvrp` seconds from
scratch on the same instance (0: no PyVRP). The machine (CPU model, flags, threads) comes first.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from common.machine import describe


def peak_rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def size_instances(kind: str, route_size: str, n: int, count: int) -> Any:
    """`count` + 1 generated X-recipe instances of n customers from the size's fixed seed (the
    first a warm-up, not counted): the instances every caller of this benchmark decodes."""
    from common.config import ProblemConfig
    from common.vrp import generate

    return generate(ProblemConfig(kind=kind, num_customers=n, source="uchoa", route_size=route_size),
                    count + 1, seed=1000 + n)


def pyvrp_costs(inst: Any, pyvrp_s: float) -> list[float]:
    """PyVRP's cost from scratch in `pyvrp_s` seconds on each counted instance (all but the first)."""
    from common.vrp.reference import solve_pyvrp

    return [solve_pyvrp(inst.locs[i].double().numpy(), inst.demand[i].long().numpy(), int(inst.capacity[i]),
                        inst.split, False, pyvrp_s, 0).cost for i in range(1, inst.batch_size)]


def decode_figures(policy: Any, inst: Any, decodes: list[str], refs: list[float]) -> dict[str, Any]:
    """Per decoding: the median seconds per instance (one at a time, after the warm-up instance),
    the mean cost and, with `refs`, the mean gap to them in %."""
    import torch

    from common.model.decoding import get_decoding

    out: dict[str, Any] = {}
    for text in decodes:
        dec = get_decoding(text)
        times, costs = [], []
        for i in range(inst.batch_size):
            one = inst.index(slice(i, i + 1))
            t0 = time.perf_counter()
            with torch.no_grad():
                roll = dec.run(policy, one, 0)
            dt = time.perf_counter() - t0
            if i:
                times.append(dt)
                costs.append(float(roll.cost[0]))
        row: dict[str, Any] = {"s_per_instance": statistics.median(times), "mean_cost": statistics.fmean(costs)}
        if refs:
            row["gap_to_pyvrp_pct"] = statistics.fmean(100 * (c - r) / r for c, r in zip(costs, refs))
        out[text] = row
    return out


def one_size(checkpoint: str, n: int, count: int, decodes: list[str], pyvrp_s: float, threads: int) -> dict[str, Any]:
    """The figures of one size, in this process."""
    from common.threads import set_threads
    from learner.checkpoint import latest_checkpoint, policy_from_checkpoint

    set_threads(threads)
    path = latest_checkpoint(checkpoint)
    if path is None:
        raise SystemExit(f"large_instances.py: no checkpoint in {checkpoint}")
    policy, cfg, _ = policy_from_checkpoint(path, compile_decoder=False)
    inst = size_instances(cfg.problem.kind, cfg.problem.route_size, n, count)
    refs = pyvrp_costs(inst, pyvrp_s) if pyvrp_s > 0 else []
    out: dict[str, Any] = {"n": n, "instances": count, **decode_figures(policy, inst, decodes, refs)}
    out["peak_rss_mb"] = peak_rss_mb()
    if refs:
        out[f"pyvrp_{pyvrp_s:g}s_mean_cost"] = statistics.fmean(refs)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default="pretrained/general-cvrp")
    ap.add_argument("--sizes", default="100,200,500,1000")
    ap.add_argument("--count", type=int, default=3)
    ap.add_argument("--decode", default="greedy,greedy-aug:8")
    ap.add_argument("--pyvrp", type=float, default=2.0, help="seconds of PyVRP per instance for the gap (0: none)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--one", type=int, default=None, help=argparse.SUPPRESS)  # a child: one size, JSON out
    args = ap.parse_args(argv)
    try:
        sizes = [int(x) for x in args.sizes.split(",") if x]
    except ValueError:
        sizes = []
    decodes = [d for d in args.decode.split(",") if d]
    if not sizes or min(sizes) < 2 or args.count < 1 or args.threads < 1 or args.pyvrp < 0 or not decodes:
        print("large_instances.py: --sizes needs integers >= 2, --count and --threads >= 1, --pyvrp >= 0, "
              "--decode at least one decoding", file=sys.stderr)
        return 2
    if args.one is not None:
        print(json.dumps(one_size(args.checkpoint, args.one, args.count, decodes, args.pyvrp, args.threads)))
        return 0
    from common.threads import set_threads

    set_threads(args.threads)
    print(describe(), flush=True)
    for n in sizes:
        cmd = [sys.executable, "-m", "benchmarks.large_instances", "--one", str(n), "--checkpoint", args.checkpoint,
               "--count", str(args.count), "--decode", args.decode, "--pyvrp", str(args.pyvrp),
               "--threads", str(args.threads)]
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode != 0:
            print(f"n = {n}: failed: {(done.stderr.strip().splitlines() or ['?'])[-1]}", flush=True)
            continue
        r = json.loads(done.stdout.strip().splitlines()[-1])
        parts = [f"{d}: {r[d]['s_per_instance']:.3f} s, cost {r[d]['mean_cost']:.2f}"
                 + (f", gap {r[d]['gap_to_pyvrp_pct']:+.2f} %" if "gap_to_pyvrp_pct" in r[d] else "")
                 for d in decodes]
        print(f"n = {n:5d}: peak RSS {r['peak_rss_mb']:.0f} MB; " + "; ".join(parts), flush=True)
        print(json.dumps(r), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
