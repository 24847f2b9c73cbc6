"""Training episodes/s of `launch.local --actors 1` and `--actors 2` against serial mode.

    python -m benchmarks.distributed_throughput [--preset paper] [--epochs 3] [--batches 30] [--actors 0 1 2]
    python -m benchmarks.distributed_throughput --epochs 3 --batches 100 --actors 0 2 --budget-epochs 600

Each mode trains the same configuration from scratch in its own run folder; the figure is the
learner's accepted instances per second (metrics.csv), averaged over the epochs after the first
(the first epoch uses the exponential warm-up baseline, so no greedy baseline rollout). For the
distributed modes it also prints where the time goes: the learner's update / publish / idle share
of its wall time and each actor's rollout / waiting / load / send shares.
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_mode(actors: int, args: argparse.Namespace, tmp: Path) -> float:
    run_id = f"bench-a{actors}"
    cmd = [sys.executable, "-m", "launch.local", "--actors", str(actors), "--preset", args.preset, "--epochs",
           str(args.epochs), "--batches", str(args.batches), "--runs-dir", str(tmp), "--run-id", run_id,
           "--no-progress",
           *sum((["--set", s] for s in args.set), [])]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{p.stdout}\n{p.stderr}")
    run = tmp / run_id
    with (run / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    steady = [float(r["instances_per_s"]) for r in rows[1:]] or [float(rows[0]["instances_per_s"])]
    ips = sum(steady) / len(steady)
    label = "serial" if actors == 0 else f"{actors} actor(s)"
    print(f"{label:12s}: {ips:7.0f} inst/s (epochs 1..{len(rows) - 1}), run wall {wall:.0f} s")
    if args.budget_epochs:
        # an epoch's wall time, its end included (baseline rule, validation, checkpoint), from epoch 1 on
        # (epoch 0 has the warm-up baseline, no greedy rollouts)
        epoch_s = [float(r["epoch_s"]) for r in rows[1:]] or [float(rows[0]["epoch_s"])]
        mean_s = sum(epoch_s) / len(epoch_s)
        print(f"    epoch wall {mean_s:.1f} s ({args.batches} batches) -> {args.budget_epochs} epochs: "
              f"{args.budget_epochs * mean_s / 3600:.1f} h")
    if actors:
        ls = json.loads((run / "learner_stats.json").read_text())
        tm = ls["timing"]
        w = tm.get("wall_s", 1.0)
        idle = w - tm["update_s"] - tm["publish_s"] - tm["epoch_end_s"]
        print(f"    learner: update {tm['update_s'] / w:5.1%}, publish {tm['publish_s'] / w:5.1%}, "
              f"epoch end {tm['epoch_end_s'] / w:5.1%}, waiting for batches {idle / w:5.1%} of {w:.0f} s; "
              f"{ls['accepted']} accepted, {ls['dropped_stale']} stale; mean lag "
              f"{sum(float(r['policy_lag']) for r in rows) / len(rows):.2f} versions")
        for f in sorted((run / "actors").glob("*.json")):
            s = json.loads(f.read_text())
            t = s["timing"]
            tot = sum(t.values()) or 1.0
            print(f"    actor {s['actor']}: {s['sent']} batches; rollout {t['rollout_s'] / tot:5.1%}, "
                  f"waiting for acks {t['wait_s'] / tot:5.1%}, weight loads {t['load_s'] / tot:5.1%}, "
                  f"send {t['send_s'] / tot:5.1%} of {tot:.0f} s")
    return ips


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--batches", type=int, default=30)
    ap.add_argument("--actors", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE")
    ap.add_argument("--budget-epochs", type=int, default=0,
                    help="also extrapolate the wall time of this many epochs from the measured ones (600: the "
                         "paper's full budget with --batches 100)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as d:
        res = {n: run_mode(n, args, Path(d)) for n in args.actors}
    if 0 in res:
        for n, v in res.items():
            if n:
                print(f"{n} actor(s) / serial: {v / res[0]:.2f}x")


if __name__ == "__main__":
    main()
