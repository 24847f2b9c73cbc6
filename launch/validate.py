"""Validate checkpoints on a run's validation set: mean greedy cost, in all and per size.

    python -m launch.validate runs/RUN [more runs or checkpoint files] [--recalibrate] [--csv F]

Which checkpoint to export: every file given (a run folder: all its kept checkpoints) is decoded,
batched, on the same set: by default the validation set of the first file's run (its seed and
`train.val_size`; for a run across sizes every size alike, learner/trainer.py), which is where
metrics.csv's `val_cost` comes from. `--recalibrate` first sets the batch-norm statistics from the
run's norm-calibration set, as the learner does at each epoch end: a checkpoint taken mid-epoch, or
one from before the sets spanned the sizes, is then judged as an epoch end would judge it.
`--set-of RUN` judges every file on that run's (or checkpoint's) validation set instead, so that
checkpoints trained on other sizes or shapes of the same problem kind compare on one set (a
fine-tune on larger instances against its start, on the start's set and on its own).
"""

from __future__ import annotations

import argparse
import csv
import sys
from collections.abc import Sequence
from pathlib import Path

from common.config import config_from_dict
from common.errors import ConfigError, run_main
from common.threads import set_threads
from evaluation.checkpoints import checkpoint_paths, judge_checkpoints
from learner.checkpoint import load_checkpoint
from learner.core import calibration_set, validation_set


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m launch.validate", description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoints", type=Path, nargs="+", help="run folders or checkpoint files")
    ap.add_argument("--num", type=int, default=None, help="instances (default: the run's train.val_size)")
    ap.add_argument("--seed", type=int, default=None, help="the set's seed (default: the run's train.seed)")
    ap.add_argument("--recalibrate", action="store_true",
                    help="batch-norm statistics from the run's calibration set first, as at an epoch end")
    ap.add_argument("--set-of", type=Path, default=None, metavar="RUN",
                    help="the validation set of this run folder or checkpoint (default: the first file's); "
                         "files of other sizes and shapes of the same problem kind are then accepted")
    ap.add_argument("--csv", type=Path, default=None, help="also write the table here")
    ap.add_argument("--threads", type=int, default=0)
    args = ap.parse_args(argv)
    if args.num is not None and args.num < 1:
        raise ConfigError("--num must be >= 1")
    set_threads(args.threads)
    paths = checkpoint_paths(args.checkpoints)
    source = args.set_of or paths[0]  # whose validation set (a run's kept checkpoints share its configuration)
    first = config_from_dict(load_checkpoint(checkpoint_paths([source])[-1])["config"])
    seed = first.train.seed if args.seed is None else args.seed
    sets = validation_set(first, args.num, seed)  # the learner's own sets (learner/core.py)
    calib = calibration_set(first)
    sizes = [b.num_nodes - 1 for b in sets]
    print(f"{sum(b.batch_size for b in sets):,} instances of {first.preset or 'the run'}'s validation set "
          f"(seed {seed}), n = {', '.join(map(str, sizes))}; greedy; norms "
          + ("recalibrated on the run's calibration set" if args.recalibrate else "as saved"))
    header = ["checkpoint", "version", "mean", *(f"n{n}" for n in sizes)]
    rows = judge_checkpoints(paths, source, first, sets, calib if args.recalibrate else None, args.set_of is not None)
    means = [float(r[2]) for r in rows]
    best = min(range(len(rows)), key=means.__getitem__)
    print(f"lowest mean: {rows[best][0]} ({means[best]:.4f})")
    if args.csv:
        with args.csv.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(header)
            w.writerows(rows)
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
