"""Issue 41's ablation: Kool's Attention Model on the general recipe against the distance-aware
attention, the local view and multi-start training, each alone and all combined, at equal
training episodes on one machine; every trained variant then on the shipped suites and on
generated X-recipe instances of growing size.

    python -m experiments.ablation [--kind cvrp] [--variants base,icam,local,multistart,all]
        [--epochs 10 --batches 100 --batch-size 256] [--local-k 16] [--group-size 16]
        [--set section.field=value ...] [--out studies/ablation41] [--jobs 2] [--threads 2]
        [--suite-sets X,A,B,E,P,XML100] [--limit 0] [--fleet file]
        [--sizes 100,200,500,1000 --count 8 --pyvrp 2] [--decode greedy,greedy-aug:8] [--eval-only]

Variants (each the `general-{kind}` preset plus `--set` plus its own change):
  base        the preset as it is (Kool's model, the t-test rollout baseline)
  icam        `model.distance_bias=icam` (ICAM's -alpha_h * log(n) * d_ij on every attention score)
  local       `model.local_k=K` (ELG's local policy over the K nearest feasible customers)
  multistart  `train.baseline=multistart`, `train.group_size=G` (POMO's multi-start training)
  all         the three together
Every variant trains `--epochs` x `--batches` x `--batch-size` episodes from the same seed (the
same instances in the same order; a multi-start batch holds batch_size / G instances, each G
times) and is validated each epoch on one common validation set; runs resume from their
checkpoints (experiments.harness). Then each variant's last checkpoint is evaluated one
instance at a time as `experiments.suite` does (`launch.eval`'s code; CVRPLIB's or DIMACS SDVRP's
sets, gaps to the shipped references) and on `--count` generated instances per size (gaps to
PyVRP run `--pyvrp` s from scratch on the same instances, computed once for all variants). Printed:
the machine, one table row per variant (episodes, training hours as the sum of its epochs' times,
final validation cost, each set's and size's mean gap per decoding); written: `--out`/ablation.json.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path
from typing import Any

from common.config import Config, load_config
from common.errors import ConfigError
from common.machine import describe, machine_info
from common.threads import set_threads

VARIANTS = ("base", "icam", "local", "multistart", "all")
SUITE_OF = {"cvrp": "cvrplib", "sdvrp": "dimacs-sdvrp"}


def variant_overrides(name: str, local_k: int, group_size: int) -> list[str]:
    """The config overrides that make variant `name` out of the base recipe."""
    parts = {"icam": ["model.distance_bias=icam"], "local": [f"model.local_k={local_k}"],
             "multistart": ["train.baseline=multistart", f"train.group_size={group_size}"]}
    if name == "base":
        return []
    if name == "all":
        return [o for k in ("icam", "local", "multistart") for o in parts[k]]
    if name in parts:
        return parts[name]
    raise ConfigError(f"unknown variant {name!r} (one of {', '.join(VARIANTS)})")


def variant_configs(kind: str, names: list[str], common: list[str], local_k: int, group_size: int
                    ) -> dict[str, Config]:
    return {n: load_config(f"general-{kind}", overrides=[*common, *variant_overrides(n, local_k, group_size)])
            for n in names}


def evaluate(run: Path, kind: str, sets: str | None, limit: int, fleet: str, decodes: list[str],
             sizes: dict[int, Any], refs: dict[int, list[float]]) -> dict[str, Any]:
    """One trained variant on the suite (per set and decoding: mean gap %, mean s per instance,
    instances) and on the generated sizes (per size and decoding: `decode_figures`)."""
    from benchmarks.large_instances import decode_figures
    from experiments.suite import evaluate_decodes, read_rows, set_means
    from learner.checkpoint import latest_checkpoint, policy_from_checkpoint

    path = latest_checkpoint(run / "checkpoints")
    if path is None:
        raise ConfigError(f"{run} has no checkpoint to evaluate")
    suite = SUITE_OF[kind]
    evaluate_decodes(str(path), suite, sets, limit, fleet, decodes, None, 0.0, run / "eval")
    rows = [r for d in decodes for r in read_rows(run / "eval" / d.replace(":", ""), suite, d, None)]
    policy, _, _ = policy_from_checkpoint(path, compile_decoder=False)
    generated = {str(n): decode_figures(policy, inst, decodes, refs[n]) for n, inst in sizes.items()}
    return {"checkpoint": str(path), "suite": suite, "sets": set_means(rows, decodes), "generated": generated}


def table(results: dict[str, dict[str, Any]], decodes: list[str]) -> list[str]:
    """One markdown row per variant: its budget, then each set's and size's gap per decoding."""
    first = next(iter(results.values()))
    sets = list(first["eval"]["sets"])
    sizes = list(first["eval"]["generated"])
    cols = [f"{s} {d}" for s in sets for d in decodes] + [f"n={n} {d}" for n in sizes for d in decodes]
    lines = ["| variant | episodes | training h | val cost | " + " | ".join(cols) + " |",
             "| --- " * (4 + len(cols)) + "|"]
    for name, r in results.items():
        ev = r["eval"]
        cells = [f"{ev['sets'].get(s, {}).get(d, {}).get('gap_pct', float('nan')):.2f}" for s in sets for d in decodes]
        cells += [f"{ev['generated'][n][d].get('gap_to_pyvrp_pct', float('nan')):+.2f}" for n in sizes for d in decodes]
        lines.append(f"| {name} | {r['episodes']:,} | {r['train_hours']:.2f} | {r['val_cost']:.4f} | "
                     + " | ".join(cells) + " |")
    return lines


def main(argv: list[str] | None = None) -> int:
    from benchmarks.large_instances import pyvrp_costs, size_instances
    from experiments.harness import run_variants
    from learner.core import validation_set
    from learner.runfiles import read_metrics, write_json

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--kind", choices=sorted(SUITE_OF), default="cvrp")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--epochs", type=int, default=10)
    ap.add_argument("--batches", type=int, default=100)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--local-k", type=int, default=16)
    ap.add_argument("--group-size", type=int, default=16)
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.FIELD=VALUE")
    ap.add_argument("--out", type=Path, default=Path("studies/ablation41"))
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--suite-sets", default=None, help="the suite's sets to evaluate (default: all of them)")
    ap.add_argument("--limit", type=int, default=0, help="instances per set (0: all)")
    ap.add_argument("--fleet", default="file")
    ap.add_argument("--sizes", default="100,200,500,1000")
    ap.add_argument("--count", type=int, default=8)
    ap.add_argument("--pyvrp", type=float, default=2.0)
    ap.add_argument("--decode", default="greedy,greedy-aug:8")
    ap.add_argument("--eval-only", action="store_true", help="evaluate the runs in --out, train nothing")
    args = ap.parse_args(argv)
    names = [v for v in args.variants.split(",") if v]
    decodes = [d for d in args.decode.split(",") if d]
    try:
        sizes_n = [int(x) for x in args.sizes.split(",") if x]
    except ValueError:
        sizes_n = [-1]
    problems = [(not names or len(set(names)) != len(names), "--variants: distinct names, at least one"),
                (min(args.epochs, args.batches, args.batch_size, args.jobs, args.threads) < 1,
                 "--epochs, --batches, --batch-size, --jobs and --threads must be >= 1"),
                (any(n < 2 for n in sizes_n) or args.count < 1 or args.pyvrp <= 0,
                 "--sizes needs integers >= 2, --count >= 1, --pyvrp > 0"),
                (not decodes, "--decode: at least one decoding")]
    bad = [msg for failed, msg in problems if failed]
    if bad:
        print(f"ablation.py: {bad[0]}", file=sys.stderr)
        return 2
    common = [f"train.epochs={args.epochs}", f"train.batches_per_epoch={args.batches}",
              f"train.batch_size={args.batch_size}", *args.overrides]
    try:
        configs = variant_configs(args.kind, names, common, args.local_k, args.group_size)
    except ConfigError as exc:
        print(f"ablation.py: {exc}", file=sys.stderr)
        return 2
    set_threads(args.threads)
    print(describe(), flush=True)
    base = next(iter(configs.values()))
    val = validation_set(base)
    if not args.eval_only:
        run_variants(configs, 1, args.out, {n: val for n in configs}, jobs=args.jobs, threads=args.threads,
                     csv_name="ablation.csv")
    sizes = {n: size_instances(args.kind, base.problem.route_size, n, args.count) for n in sizes_n}
    refs = {n: pyvrp_costs(inst, args.pyvrp) for n, inst in sizes.items()}
    results: dict[str, dict[str, Any]] = {}
    for name, cfg in configs.items():
        run = args.out / f"{name}-s0"
        rows = read_metrics(run / "metrics.csv")
        if len(rows) < cfg.train.epochs:
            print(f"ablation.py: {run} has {len(rows)} of {cfg.train.epochs} epochs; train it first", file=sys.stderr)
            return 1
        results[name] = {"overrides": variant_overrides(name, args.local_k, args.group_size),
                         "episodes": cfg.train.epochs * cfg.train.batches_per_epoch * cfg.train.batch_size,
                         "train_hours": sum(float(r["epoch_s"]) for r in rows[: cfg.train.epochs]) / 3600,
                         "val_cost": float(rows[cfg.train.epochs - 1]["val_cost"]),
                         "eval": evaluate(run, args.kind, args.suite_sets, args.limit, args.fleet, decodes, sizes,
                                          refs)}
    report = {"machine": machine_info(), "argv": sys.argv[1:] if argv is None else argv, "common": common,
              "pyvrp_s": args.pyvrp, "pyvrp_mean_cost": {str(n): statistics.fmean(r) for n, r in refs.items()},
              "variants": results}
    write_json(args.out / "ablation.json", report)
    for line in table(results, decodes):
        print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
