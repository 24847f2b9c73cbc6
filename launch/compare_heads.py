"""The paper's comparison: quantum-head against classical-head encoders on the same data and budget.

    python -m launch.compare_heads --preset paper --seeds 4 --epochs E [--batches B] [--set ...]

Trains `--seeds` runs with the preset's quantum encoder heads and as many with its classical
counterpart (`paper` -> `paper-classical`: 6 dot-product heads per layer, everything else equal).
Run k of either kind uses the same training seed, hence the same instances in the same order,
the same sampling stream and the same budget; all runs are evaluated each epoch on one common
greedy validation set. Writes `runs/<id>/compare.csv` (one row per run and epoch),
`runs/<id>/compare.png` (per-epoch validation cost of every run and the two means) and each
run's own folder (config, metrics, checkpoints) under `runs/<id>/<kind>-s<k>/`.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import logging
import statistics
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from common.config import PRESETS, Config, load_config
from common.errors import ConfigError, run_main
from common.threads import set_threads
from common.vrp import Instances, generate, stream_seed
from common.wire.protocol import Stream

log = logging.getLogger(__name__)

KINDS = ("quantum", "classical")
COLUMNS = ["kind", "seed", "epoch", "episodes", "val_cost", "train_cost", "baseline_cost", "win_rate",
           "baseline_updates", "epoch_s", "advantage_std", "grad_norm", "grad_norm_max"]
VAL_TAG = Stream.COMPARE_VAL  # seed-stream tag of the common validation set


def head_configs(preset: str, overrides: list[str]) -> dict[str, Config]:
    """The quantum-head config of `preset` and its classical twin (same everything but the heads)."""
    q = load_config(preset, overrides=overrides)
    if q.model.quantum_heads == 0:
        raise ConfigError(f"preset {preset!r} has no quantum encoder heads to compare")
    twin = f"{preset}-classical"
    if twin in PRESETS:
        c = load_config(twin, overrides=overrides)
    else:  # no named twin: the same number of heads, all classical
        c = load_config(preset, overrides=overrides)
        c.model.classical_heads += c.model.quantum_heads
        c.model.quantum_heads = 0
    if c.model.quantum_heads:
        raise ConfigError(f"the classical twin of {preset!r} still has quantum heads (check --set)")
    return {"quantum": q, "classical": c.validate()}


def run_variants(configs: dict[str, Config], seeds: int, out: Path, val_sets: dict[str, Instances],
                 progress: bool = False, csv_name: str = "compare.csv") -> list[dict[str, Any]]:
    """Train every variant `seeds` times (run k of each with training seed base + k, so the same
    instances in the same order and the same budget) and validate each epoch on the variant's
    greedy validation set; rows also go to `out/csv_name` as they come."""
    from learner.trainer import Trainer

    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    with (out / csv_name).open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        for k in range(seeds):
            for kind, base in configs.items():
                cfg = dataclasses.replace(base)
                cfg.train = dataclasses.replace(cfg.train, seed=base.train.seed + k)
                trainer = Trainer(cfg, out / f"{kind}-s{k}", progress, val_set=val_sets[kind])
                untrained = trainer.core.validate(trainer.val_set)
                row0 = {"kind": kind, "seed": k, "epoch": -1, "episodes": 0, "val_cost": untrained}
                w.writerow(row0)
                rows.append(row0)
                for r in trainer.run():
                    row = {"kind": kind, "seed": k, "epoch": r["epoch"],
                           "episodes": (r["epoch"] + 1) * cfg.train.batches_per_epoch * cfg.train.batch_size,
                           "val_cost": r["val_cost"], "train_cost": r["cost"], "baseline_cost": r["baseline_cost"],
                           **{c: r[c] for c in ("win_rate", "baseline_updates", "epoch_s", "advantage_std",
                                                "grad_norm", "grad_norm_max")}}
                    w.writerow(row)
                    rows.append(row)
                f.flush()
                log.info("%s seed %d: val cost %.4f -> %.4f", kind, k, untrained, rows[-1]["val_cost"])
    return rows


def run_comparison(preset: str, seeds: int, overrides: list[str], out: Path, val_size: int = 1000,
                   progress: bool = False) -> list[dict[str, Any]]:
    """Quantum heads against their classical twin on one common validation set."""
    configs = head_configs(preset, overrides)
    val_set = generate(configs["quantum"].problem, val_size, stream_seed(configs["quantum"].train.seed, VAL_TAG))
    return run_variants(configs, seeds, out, {kind: val_set for kind in configs}, progress)


def summarize(rows: list[dict[str, Any]]) -> dict[str, dict[int, tuple[float, float]]]:
    """Per kind and epoch: (mean, standard deviation) of the validation cost over seeds."""
    out: dict[str, dict[int, tuple[float, float]]] = {}
    for kind in dict.fromkeys(r["kind"] for r in rows):
        by_epoch: dict[int, list[float]] = {}
        for r in rows:
            if r["kind"] == kind:
                by_epoch.setdefault(int(r["epoch"]), []).append(float(r["val_cost"]))
        out[kind] = {e: (statistics.fmean(v), statistics.stdev(v) if len(v) > 1 else 0.0)
                     for e, v in sorted(by_epoch.items())}
    return out


def plot(rows: list[dict[str, Any]], path: Path, title: str, ylabel: str = "greedy validation cost (mean route length)",
         labels: dict[str, str] | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kinds = list(dict.fromkeys(r["kind"] for r in rows))
    palette = {"quantum": "tab:red", "classical": "tab:blue"}
    colors = {k: palette.get(k, f"C{i}") for i, k in enumerate(kinds)}
    labels = labels or {k: f"{k} heads" for k in kinds}
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=120)
    seeds = sorted({int(r["seed"]) for r in rows})
    for kind in kinds:
        for s in seeds:
            pts = sorted((int(r["epoch"]) + 1, float(r["val_cost"])) for r in rows
                         if r["kind"] == kind and int(r["seed"]) == s)
            ax.plot(*zip(*pts), color=colors[kind], alpha=0.25, linewidth=1)
        mean = summarize(rows)[kind]
        xs = [e + 1 for e in mean]
        ax.plot(xs, [m for m, _ in mean.values()], color=colors[kind], linewidth=2.5,
                label=f"{labels[kind]} (mean of {len(seeds)})")
    ax.set_xlabel("epochs trained")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(path)


def build_parser(prog: str = "python -m launch.compare_heads", description: str = __doc__.split("\n\n")[0],
                 preset: str = "paper", seeds: int = 4) -> argparse.ArgumentParser:
    """The options every multi-run study shares (this one and launch.haul_study)."""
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
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--progress", action="store_true")
    return ap


def study_args(ap: argparse.ArgumentParser, argv: Sequence[str] | None) -> tuple[argparse.Namespace, list[str]]:
    """Parsed options (checked, threads set) and the config overrides they amount to."""
    a = ap.parse_args(argv)
    if a.seeds < 1:
        raise ConfigError("--seeds must be >= 1")
    if a.val_size < 1:
        raise ConfigError("--val-size must be >= 1")
    set_threads(a.threads)
    overrides = list(a.overrides)
    for flag, key in ((a.epochs, "train.epochs"), (a.batches, "train.batches_per_epoch"),
                      (a.batch_size, "train.batch_size")):
        if flag is not None:
            overrides.append(f"{key}={flag}")
    return a, overrides


def main(argv: Sequence[str] | None = None) -> int:
    a, overrides = study_args(build_parser(), argv)
    out = Path(a.runs_dir) / (a.run_id or f"compare-{a.preset}-{time.strftime('%Y%m%d-%H%M%S')}")
    if (out / "compare.csv").exists():
        raise ConfigError(f"{out} already holds a comparison; pick another --run-id")
    print(f"comparison folder: {out}")
    t0 = time.perf_counter()
    rows = run_comparison(a.preset, a.seeds, overrides, out, a.val_size, a.progress)
    plot(rows, out / "compare.png", f"{a.preset}: quantum vs classical encoder heads, {a.seeds} seeds")
    summary = summarize(rows)
    last = max(summary["quantum"])
    for kind in KINDS:
        m, s = summary[kind][last]
        m0, _ = summary[kind][-1]
        print(f"{kind:9s}: val cost {m0:.4f} untrained -> {m:.4f} ± {s:.4f} after {last + 1} epochs")
    print(f"wrote {out / 'compare.csv'} and {out / 'compare.png'} in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
