"""Rerun logging overhead: the same serial training with and without the recording.

    python -m benchmarks.rerun_overhead [--preset paper] [--epochs 3] [--batches 50]

Runs `launch.local --actors 0` twice from the same seed, with `--no-rerun` and with the default
recording (per-update scalars, per-epoch curves, 4 routes, every head's attention image), and
compares the mean epoch time (training plus the epoch's end: validation, logging, checkpoint).
"""

from __future__ import annotations

import argparse
import csv
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def epoch_seconds(flag: list[str], args: argparse.Namespace, tmp: Path, name: str) -> float:
    cmd = [sys.executable, "-m", "launch.local", "--actors", "0", "--preset", args.preset, "--epochs", str(args.epochs),
           "--batches", str(args.batches), "--runs-dir", str(tmp), "--run-id", name, "--no-progress", *flag]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    if p.returncode:
        raise SystemExit(p.stdout + p.stderr)
    with (tmp / name / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    return sum(float(r["epoch_s"]) for r in rows) / len(rows)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--batches", type=int, default=50)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as d:
        off = epoch_seconds(["--no-rerun"], args, Path(d), "off")
        on = epoch_seconds([], args, Path(d), "on")
        off2 = epoch_seconds(["--no-rerun"], args, Path(d), "off2")
        size = (Path(d) / "on" / "recording.rrd").stat().st_size
    base = (off + off2) / 2
    print(f"{args.preset}, {args.epochs} epochs x {args.batches} batches: epoch {base:.2f} s without Rerun "
          f"({off:.2f}, {off2:.2f}), {on:.2f} s with the recording: overhead {100 * (on / base - 1):+.1f} % "
          f"(recording {size / 1e6:.1f} MB)")


if __name__ == "__main__":
    main()
