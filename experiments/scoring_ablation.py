"""Ablation of the quantum head's scoring: learned per-head weights on <S1.S3>, <S2.S4> (ours)
against fixed equal weights, on the `paper` preset.

    python -m experiments.scoring_ablation [--seeds 2] [--epochs 3] [--batches 30]

Both variants train with the same seeds (the same instances, the same sampling streams) and are
validated each epoch on one common greedy set; prints the machine, a row per (variant, seed,
epoch), and RESULT with the final mean validation cost of each.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import tempfile
from pathlib import Path

from common.config import load_config
from common.machine import describe, machine_info
from common.threads import set_threads
from common.vrp import generate, stream_seed
from common.wire.protocol import Stream
from experiments.harness import run_variants


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--batches", type=int, default=30)
    ap.add_argument("--val-size", type=int, default=1000)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    set_threads(args.threads)
    print(describe(), flush=True)
    learned = load_config("paper", overrides=[f"train.epochs={args.epochs}", f"train.batches_per_epoch={args.batches}"])
    fixed = dataclasses.replace(learned, model=dataclasses.replace(learned.model, quantum_weights="fixed"))
    val = generate(learned.problem, args.val_size, stream_seed(learned.train.seed, Stream.COMPARE_VAL))
    rows = run_variants({"learned": learned, "fixed": fixed}, args.seeds, Path(tempfile.mkdtemp()),
                        {"learned": val, "fixed": val})
    for r in rows:
        print(json.dumps({k: r[k] for k in ("kind", "seed", "epoch", "val_cost")}), flush=True)
    last = max(int(r["epoch"]) for r in rows)
    final = {k: [float(r["val_cost"]) for r in rows if r["kind"] == k and int(r["epoch"]) == last]
             for k in ("learned", "fixed")}
    print("RESULT " + json.dumps({"seeds": args.seeds, "epochs": args.epochs, "batches": args.batches,
                                  **{f"{k}_final_val": statistics.fmean(v) for k, v in final.items()},
                                  "per_seed": final, "machine": machine_info()}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
