"""Does bf16 train as well as fp32? Seeds x short `kool-cvrp20` runs in each precision.

    python -m experiments.precision [--seeds 3] [--epochs 3] [--batches 40] [--batch-size 256]

Each seed trains the full kool-cvrp20 model (d 128, 3 layers, 8 heads) in fp32 and in bf16
(`train.precision`), same seed, same data; the figure is the final greedy validation cost
(1,000 instances, evaluated in each run's own precision, and in fp32 for both). Prints the
machine, one JSON line per run, then RESULT with the mean costs and their relative gap.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

from common.config import load_config
from common.machine import describe, machine_info
from common.threads import set_threads
from learner.trainer import Trainer


def run(seed: int, precision: str, args: argparse.Namespace, out: Path) -> dict:
    cfg = load_config("kool-cvrp20", overrides=[
        f"train.seed={seed}", f"train.precision={precision}", f"train.epochs={args.epochs}",
        f"train.batches_per_epoch={args.batches}", f"train.batch_size={args.batch_size}", "train.lr=1e-3",
        "train.val_size=1000", "train.ttest_size=2000"])
    t = Trainer(cfg, out / f"{precision}-s{seed}", progress=False)
    t0 = time.perf_counter()
    rows = t.run()
    wall = time.perf_counter() - t0
    t.core.policy.precision = "fp32"  # the same weights, validated in fp32
    val_fp32 = t.core.validate(t.val_set)
    return {"seed": seed, "precision": precision, "val_cost": rows[-1]["val_cost"], "val_cost_in_fp32": val_fp32,
            "first_epoch_val": rows[0]["val_cost"], "wall_s": wall}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--batches", type=int, default=40)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    set_threads(args.threads)
    print(describe(), flush=True)
    out = Path(tempfile.mkdtemp(prefix="qroute-precision-"))
    res: dict[str, list[dict]] = {"fp32": [], "bf16": []}
    for seed in range(1, args.seeds + 1):
        for precision in ("fp32", "bf16"):
            r = run(seed, precision, args, out)
            print(json.dumps(r), flush=True)
            res[precision].append(r)
    mean = {p: statistics.mean(r["val_cost"] for r in rs) for p, rs in res.items()}
    print("RESULT " + json.dumps({
        "seeds": args.seeds, "epochs": args.epochs, "batches": args.batches, "batch_size": args.batch_size,
        "fp32_mean_val": mean["fp32"], "bf16_mean_val": mean["bf16"],
        "bf16_gap_pct": 100 * (mean["bf16"] / mean["fp32"] - 1),
        "bf16_mean_val_in_fp32": statistics.mean(r["val_cost_in_fp32"] for r in res["bf16"]),
        "machine": machine_info()}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
