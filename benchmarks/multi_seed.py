"""Many seeds on one machine: 8 `paper`-preset runs (4 seeds x quantum and classical heads) trained
one after another against `--jobs 2` worker processes, and the bound on what stacking the runs into
one batched model could give.

    python -m benchmarks.multi_seed [--seeds 4] [--batches 10] [--rounds 2]

Three measurements, in interleaved rounds on one machine:
- `sequential`: experiments.compare_heads' runs one at a time on all (2) threads;
- `jobs2`: two runs at once, one thread each (`experiments.compare_heads --jobs 2`);
- `stack bound`: one `paper` run's training step at batch 8 x 128 against batch 128, instances/s.
  Eight runs stacked into one model (stacked weights, batched matmuls) do the work of the batch of
  1024 with more, smaller matmuls, so this ratio bounds what stacking could gain over sequential runs.

Per study: wall time (epoch ends included) and the runs' training instances/s (metrics.csv,
training steps only). Prints JSON lines; the last starts with RESULT.
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
import tempfile
import time
from pathlib import Path

import torch

from common.config import load_config
from common.machine import describe, machine_info
from common.threads import set_threads
from experiments.harness import run_comparison


def study(seeds: int, batches: int, jobs: int) -> dict:
    out = Path(tempfile.mkdtemp(prefix="multi-seed-"))
    over = ["train.epochs=1", f"train.batches_per_epoch={batches}"]
    set_threads(2)
    t0 = time.perf_counter()
    run_comparison("paper", seeds, over, out, val_size=512, jobs=jobs, threads=2)
    wall = time.perf_counter() - t0
    steps_s = []  # each run's training time (steps only)
    for run in sorted(p for p in out.iterdir() if p.is_dir()):
        with (run / "metrics.csv").open() as f:
            rows = list(csv.DictReader(f))
        steps_s += [batches * 128 / float(r["instances_per_s"]) for r in rows]
    runs = 2 * seeds
    # instances/s of the whole study's training: all runs' episodes over the time the runs trained,
    # divided among the runs that trained at once
    episodes = runs * batches * 128
    return {"mode": "sequential" if jobs == 1 else f"jobs{jobs}", "runs": runs, "wall_s": wall,
            "study_inst_s": episodes / wall, "train_inst_s": episodes / (sum(steps_s) / jobs)}


def step_rate(batch: int, steps: int) -> float:
    """instances/s of one paper run's serial training step (sampling, intake, baseline, update)."""
    from learner.core import LearnerCore
    from learner.sources import InProcessActor

    set_threads(2)
    cfg = load_config("paper", overrides=["train.warmup_epochs=0", f"train.batch_size={batch}"])
    core = LearnerCore(cfg)
    actor = InProcessActor(cfg)
    actor.open(core)
    core.update(actor.next())  # warm-up
    t0 = time.perf_counter()
    for _ in range(steps):
        r = actor.next()
        assert r is not None
        core.update(r)
    return batch * steps / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--batches", type=int, default=10)
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args(argv)
    print(describe(), flush=True)
    res: dict[str, list[dict]] = {"sequential": [], "jobs2": []}
    bound: list[float] = []
    for _ in range(args.rounds):
        for jobs in (1, 2):
            r = study(args.seeds, args.batches, jobs)
            print(json.dumps(r), flush=True)
            res[r["mode"]].append(r)
        small, big = step_rate(128, 8), step_rate(1024, 2)
        print(json.dumps({"mode": "stack bound", "b128_inst_s": small, "b1024_inst_s": big, "ratio": big / small}),
              flush=True)
        bound.append(big / small)

    def med(mode: str, key: str) -> float:
        return statistics.median(r[key] for r in res[mode])

    print("RESULT " + json.dumps({
        "runs": 2 * args.seeds, "batches": args.batches, "rounds": args.rounds, "torch": torch.__version__,
        "sequential_wall_s": med("sequential", "wall_s"), "jobs2_wall_s": med("jobs2", "wall_s"),
        "jobs2_over_sequential_wall": med("sequential", "wall_s") / med("jobs2", "wall_s"),
        "jobs2_over_sequential_train": med("jobs2", "train_inst_s") / med("sequential", "train_inst_s"),
        "stack_bound_b1024_over_b128": statistics.median(bound), "machine": machine_info()}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
