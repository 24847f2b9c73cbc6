"""How many seeds a comparison needs: a Monte Carlo of the project's own verdict rule
(`experiments/report.py`: `two_samples`, `verdict`) with a study's observed spreads.

    python -m experiments.power [--summary studies/cmp50/summary.json] [--seeds 4,6,9,12,16,24]
        [--draws 2000] [--seed 0]

For each measure of the study's `summary.json` (the final cost, the curve mean) and each number of
seeds per kind, `--draws` studies are drawn: each kind's values from a normal distribution with
its observed sd, the quantum mean the classical mean plus a true difference (the observed one, and
0); each drawn study is judged by `verdict` at the study's own margin (`claim.margin`,
`claim.margin_speed`). Printed: the share of drawn studies the rule calls supported, undecided and
contradicted, per measure, true difference and seed count. The normal model is an assumption
(four runs a kind cannot show a distribution's shape: one stalled classical seed makes most of its
sd), so the figures say how far a decision is, not when it will come."""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path
from typing import Any

import numpy as np

from experiments.report import two_samples, verdict


def shares(mean_a: float, sd_a: float, mean_b: float, sd_b: float, n: int, margin: float, draws: int,
           rng: np.random.Generator) -> dict[str, float]:
    """The verdicts' shares over `draws` studies of `n` runs a kind."""
    counts = {"supported": 0, "undecided": 0, "contradicted": 0}
    for _ in range(draws):
        va = rng.normal(mean_a, sd_a, n).tolist()
        vb = rng.normal(mean_b, sd_b, n).tolist()
        counts[verdict(two_samples(va, vb), margin)] += 1
    return {k: v / draws for k, v in counts.items()}


def measures(summary: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Each measure's observed values and margin from a comparison's summary.json."""
    q, c, claim = summary["quantum"], summary["classical"], summary["claim"]
    return {"final cost": {"a": q["final_val_cost"], "b": c["final_val_cost"], "margin": claim["margin"]},
            "curve mean": {"a": q["curve_mean"], "b": c["curve_mean"], "margin": claim["margin_speed"]}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--summary", default="studies/cmp50/summary.json")
    ap.add_argument("--seeds", default="4,6,9,12,16,24")
    ap.add_argument("--draws", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    try:
        counts = [int(x) for x in args.seeds.split(",") if x]
        summary = json.loads(Path(args.summary).read_text())
        found = measures(summary)
    except (ValueError, OSError, KeyError, TypeError) as exc:
        print(f"power.py: {args.summary} or --seeds: {exc}", file=sys.stderr)
        return 2
    if not counts or min(counts) < 2 or args.draws < 1:
        print("power.py: --seeds integers >= 2, --draws >= 1", file=sys.stderr)
        return 2
    rng = np.random.default_rng(args.seed)
    print(f"{args.summary}: {args.draws} drawn studies per cell (normal, the observed sds; supported / undecided / "
          "contradicted)")
    for name, m in found.items():
        a, b = [float(x) for x in m["a"]], [float(x) for x in m["b"]]
        sd_a, sd_b, observed = statistics.stdev(a), statistics.stdev(b), statistics.fmean(a) - statistics.fmean(b)
        print(f"{name}: quantum sd {sd_a:.3f}, classical sd {sd_b:.3f}, observed difference {observed:+.3f}, "
              f"margin {float(m['margin']):.3f}")
        for true in (observed, 0.0):
            cells = []
            for n in counts:
                s = shares(statistics.fmean(b) + true, sd_a, statistics.fmean(b), sd_b, n, float(m["margin"]),
                           args.draws, rng)
                cells.append(f"{n}: {s['supported']:.2f}/{s['undecided']:.2f}/{s['contradicted']:.2f}")
            print(f"  true difference {true:+.3f}: " + ", ".join(cells), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
