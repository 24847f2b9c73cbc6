"""Start a training run on this machine.

    python -m launch.local --actors 0 [--preset P] [--epochs E] [--set section.field=value ...]

`--actors 0` (or `--serial`) runs the learner with an in-process actor: one process, no network.
The distributed mode (`--actors N` with N >= 1, Zenoh on loopback) is not built yet.
"""

from __future__ import annotations

import argparse
import logging
import time
from collections.abc import Sequence
from pathlib import Path

from common.config import PRESETS, load_config
from common.errors import ConfigError, run_main
from common.threads import set_threads

log = logging.getLogger(__name__)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m launch.local", description=__doc__.split("\n\n")[0])
    ap.add_argument("--actors", type=int, default=0, help="number of actor processes (0: serial)")
    ap.add_argument("--serial", action="store_true", help="same as --actors 0")
    ap.add_argument("--preset", default=None, help=f"one of {', '.join(sorted(PRESETS))}")
    ap.add_argument("--config", default=None, help="TOML file with [problem], [model], [train] sections")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.FIELD=VALUE")
    ap.add_argument("--epochs", type=int, default=None)
    ap.add_argument("--batches", type=int, default=None, help="batches per epoch")
    ap.add_argument("--batch-size", type=int, default=None)
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--run-id", default=None)
    ap.add_argument("--runs-dir", default="runs")
    ap.add_argument("--resume", default=None, metavar="RUN", help="continue a run (its id or folder)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: all cores)")
    ap.add_argument("--no-progress", action="store_true")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    from learner.trainer import Trainer

    a = build_parser().parse_args(argv)
    if a.actors < 0:
        raise ConfigError("--actors must be >= 0")
    if a.actors > 0 and not a.serial:
        raise ConfigError("distributed mode (--actors >= 1) is not available yet; use --actors 0")
    set_threads(a.threads)
    overrides = list(a.overrides)
    for flag, key in ((a.epochs, "train.epochs"), (a.batches, "train.batches_per_epoch"),
                      (a.batch_size, "train.batch_size"), (a.seed, "train.seed")):
        if flag is not None:
            overrides.append(f"{key}={flag}")
    progress = not a.no_progress
    if a.resume:
        run_dir = Path(a.resume) if Path(a.resume).is_dir() else Path(a.runs_dir) / a.resume
        extra = {"epochs": a.epochs} if a.epochs is not None else None
        trainer = Trainer.resume(run_dir, progress, extra)
        log.info("resuming %s at epoch %d, version %d", run_dir, trainer.epoch, trainer.version)
    else:
        cfg = load_config(a.preset, a.config, overrides)
        run_id = a.run_id or f"{cfg.preset}-{time.strftime('%Y%m%d-%H%M%S')}"
        run_dir = Path(a.runs_dir) / run_id
        if (run_dir / "checkpoints").exists():
            raise ConfigError(f"run {run_dir} exists; use --resume {run_id} or another --run-id")
        trainer = Trainer(cfg, run_dir, progress)
    print(f"run folder: {run_dir}")
    rows = trainer.run()
    if rows:
        last = rows[-1]
        print(f"done: epoch {last['epoch']}, version {last['version']}, val cost {last['val_cost']:.4f}")
    print(f"results in {run_dir} (config.toml, metrics.csv, checkpoints/)")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
