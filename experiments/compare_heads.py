"""The paper's comparison: quantum-head against classical-head encoders on the same data and budget.

    python -m experiments.compare_heads --preset paper --seeds 4 --epochs E [--batches B] [--set ...]
        [--jobs J] [--run-id ID [--resume]]

Trains `--seeds` runs with the preset's quantum encoder heads and as many with its classical
counterpart (`paper` -> `paper-classical`: 6 dot-product heads per layer, everything else equal).
Run k of either kind uses the same training seed, hence the same instances in the same order,
the same sampling stream and the same budget; all runs are evaluated each epoch on one common
greedy validation set. Writes `runs/<id>/compare.csv` (one row per run and epoch),
`runs/<id>/compare.png` (per-epoch validation cost of every run and the two means) and each
run's own folder (config, metrics, checkpoints) under `runs/<id>/<kind>-s<k>/`, and
`summary.json`: the final costs, curve means and baseline updates per run, Welch's t-test and the
Mann-Whitney U test of the two kinds' final costs and curve means, and the verdict on the paper's
claim (quantum heads converge as well as or faster) at a non-inferiority `--margin` (`report`).
`--docs DIR` also writes the rows and curves for the docs (`write_docs`).

A study runs in parts: Ctrl-C or SIGTERM checkpoints every run in progress, and `--resume
--run-id ID` continues each run where it stopped (a larger `--epochs` extends them all). `--jobs J`
trains J runs at once in worker processes sharing `--threads` (benchmarks/multi_seed.py measures
what that gains); every run's weights are those of the run trained alone with the same threads.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from collections.abc import Sequence
from pathlib import Path

from common.errors import ConfigError, run_main
from common.threads import set_threads
from experiments.harness import (
    KINDS,
    interrupt_on_sigterm,
    run_comparison,
)
from experiments.report import (
    plot,
    report,
    summarize,
    write_docs,
)

log = logging.getLogger(__name__)


def build_parser(prog: str = "python -m experiments.compare_heads", description: str = __doc__.split("\n\n")[0],
                 preset: str = "paper", seeds: int = 4) -> argparse.ArgumentParser:
    """The options every multi-run study shares (this one and experiments.haul_study)."""
    ap = argparse.ArgumentParser(prog=prog, description=description)
    ap.add_argument("--preset", default=preset)
    ap.add_argument("--seeds", type=int, default=seeds)
    ap.add_argument("--epochs", type=int, default=None)
    ap.add_argument("--batches", type=int, default=None, help="batches per epoch")
    ap.add_argument("--batch-size", type=int, default=None)
    ap.add_argument("--val-size", type=int, default=1000)
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.FIELD=VALUE")
    ap.add_argument("--run-id", default=None)
    ap.add_argument("--runs-dir", default="runs")
    ap.add_argument("--threads", type=int, default=0, help="torch threads in all (0: all cores), shared by --jobs")
    ap.add_argument("--jobs", type=int, default=1, help="runs trained at once, in worker processes")
    ap.add_argument("--resume", action="store_true",
                    help="continue the study in --run-id where it stopped (finished runs are kept; "
                         "a larger --epochs extends every run)")
    ap.add_argument("--progress", action="store_true")
    return ap


def study_args(ap: argparse.ArgumentParser, argv: Sequence[str] | None) -> tuple[argparse.Namespace, list[str]]:
    """Parsed options (checked, threads set) and the config overrides they amount to."""
    args = ap.parse_args(argv)
    if args.seeds < 1:
        raise ConfigError("--seeds must be >= 1")
    if args.val_size < 1:
        raise ConfigError("--val-size must be >= 1")
    if args.jobs < 1:
        raise ConfigError(f"--jobs must be >= 1, got {args.jobs}")
    if args.resume and not args.run_id:
        raise ConfigError("--resume needs the --run-id of the study to continue")
    set_threads(args.threads)
    overrides = list(args.overrides)
    for flag, key in ((args.epochs, "train.epochs"), (args.batches, "train.batches_per_epoch"),
                      (args.batch_size, "train.batch_size")):
        if flag is not None:
            overrides.append(f"{key}={flag}")
    return args, overrides


def study_folder(args: argparse.Namespace, prefix: str, csv_name: str) -> Path:
    """The study's folder: a new one, or with --resume the existing one."""
    out = Path(args.runs_dir) / (args.run_id or f"{prefix}-{args.preset}-{time.strftime('%Y%m%d-%H%M%S')}")
    if args.resume:
        if not out.is_dir():
            raise ConfigError(f"no study to resume at {out}")
    elif (out / csv_name).exists() or any(out.glob("*/checkpoints")):
        raise ConfigError(f"{out} already holds a study; continue it with --resume or pick another --run-id")
    return out


def main(argv: Sequence[str] | None = None) -> int:
    ap = build_parser()
    ap.add_argument("--margin", type=float, default=1.0,
                    help="non-inferiority margin of the verdict, in %% of the classical mean final cost")
    ap.add_argument("--docs", type=Path, default=None,
                    help="also write compare_heads.csv (kind, seed, epoch, val_cost, baseline_updates) "
                         "and compare_heads.png into this folder")
    args, overrides = study_args(ap, argv)
    if not 0 < args.margin < 100:
        raise ConfigError(f"--margin must be a percentage in (0, 100), got {args.margin}")
    out = study_folder(args, "compare", "compare.csv")
    print(f"comparison folder: {out}" + (" (resumed)" if args.resume else ""), flush=True)
    t0 = time.perf_counter()
    interrupt_on_sigterm()
    try:
        rows = run_comparison(args.preset, args.seeds, overrides, out, args.val_size, args.progress, args.jobs,
                              args.threads)
    except KeyboardInterrupt:
        print(f"stopped; every run checkpointed. Continue with: python -m experiments.compare_heads --resume "
              f"--run-id {out.name} --runs-dir {args.runs_dir} (and the same options)")
        return 0
    title = f"{args.preset}: quantum vs classical encoder heads, {args.seeds} seeds"
    plot(rows, out / "compare.png", title)
    if args.docs is not None:
        write_docs(rows, args.docs, title)
    summary = summarize(rows)
    last = max(summary["quantum"])
    for kind in KINDS:
        m, s = summary[kind][last]
        m0, _ = summary[kind][-1]
        print(f"{kind:9s}: val cost {m0:.4f} untrained -> {m:.4f} ± {s:.4f} after {last + 1} epochs")
    rep = report(rows, margin_pct=args.margin)
    (out / "summary.json").write_text(json.dumps(rep, indent=1))
    for kind in KINDS:
        print(f"{kind:9s}: final {', '.join(f'{v:.4f}' for v in rep[kind]['final_val_cost'])}; "
              f"baseline updates {rep[kind]['baseline_updates']}")
    if "welch_p" in rep:
        lo, hi = rep["difference_ci95"]
        print(f"quantum - classical: {rep['difference']:+.4f} (95 % CI {lo:+.4f} .. {hi:+.4f}); "
              f"Welch p = {rep['welch_p']:.3f}, Mann-Whitney p = {rep['mann_whitney_p']:.3f}")
    claim = rep["claim"]
    print(f"claim \"{claim['statement']}\" at a {args.margin:g} % margin ({claim['margin']:.4f}): final cost "
          f"{claim['final']}, curve mean {claim['speed']}; overall {claim['overall']}")
    print(f"wrote {out / 'compare.csv'}, {out / 'compare.png'} and {out / 'summary.json'} "
          f"in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
