"""The paper's comparison: quantum-head against classical-head encoders on the same data and budget.

    python -m launch.compare_heads --preset paper --seeds 4 --epochs E [--batches B] [--set ...]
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
import csv
import dataclasses
import json
import logging
import multiprocessing
import os
import signal
import statistics
import time
import tomllib
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

from common.config import PRESETS, Config, config_from_dict, load_config
from common.errors import ConfigError, run_main, setup_logging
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


def seeded(base: Config, k: int) -> Config:
    """Run k of a variant: the variant's config with training seed base + k."""
    cfg = dataclasses.replace(base)
    cfg.train = dataclasses.replace(cfg.train, seed=base.train.seed + k)
    return cfg


def train_one(cfg: Config, run_dir: Path, val_set: Instances, progress: bool = False,
              threads: int | None = None) -> tuple[float, list[dict[str, Any]]]:
    """Train (or continue) one run of a study to `cfg.train.epochs` epochs on its common validation
    set; returns (the untrained weights' validation cost, every epoch's metrics row). A run folder
    with a checkpoint is resumed (its config must be `cfg` but for the epoch count); one without
    starts afresh. `threads`: this process's torch threads (a parallel worker's share)."""
    if _STOPPING:
        raise KeyboardInterrupt
    try:
        return _train_one(cfg, run_dir, val_set, progress, threads)
    except KeyboardInterrupt:
        if _PARENT is not None and os.getppid() != _PARENT:  # an orphan, its run checkpointed: nobody to answer
            os._exit(0)
        raise


def _train_one(cfg: Config, run_dir: Path, val_set: Instances, progress: bool, threads: int | None
               ) -> tuple[float, list[dict[str, Any]]]:
    from learner.checkpoint import load_checkpoint
    from learner.runfiles import write_json
    from learner.trainer import Trainer

    if threads is not None:
        set_threads(threads)
    first = run_dir / "untrained.json"
    done = finished_without_checkpoint(cfg, run_dir)
    if done is not None:
        return done
    if any((run_dir / "checkpoints").glob("*.pt")):
        saved = config_from_dict(load_checkpoint(run_dir)["config"])
        if _without_epochs(saved, cfg) != _without_epochs(cfg, saved):
            raise ConfigError(f"{run_dir} was trained with another configuration than this study's "
                              "(--preset/--set/--batches/--batch-size differ); resume with the same options")
        trainer = Trainer.resume(run_dir, progress, {"epochs": cfg.train.epochs}, val_set=val_set)
    else:
        trainer = Trainer(cfg, run_dir, progress, val_set=val_set)
    if not first.exists():  # written before the first step, so a resumed run has it
        write_json(first, {"val_cost": trainer.core.validate(trainer.val_set)})
    untrained = float(json.loads(first.read_text())["val_cost"])
    trainer.run(epochs=cfg.train.epochs)
    return untrained, list(trainer.log.rows)


def finished_without_checkpoint(cfg: Config, run_dir: Path) -> tuple[float, list[dict[str, Any]]] | None:
    """A finished run carried as text alone (config.toml, metrics.csv, untrained.json; its
    checkpoints left behind, e.g. a study committed to git): its results, read back. None when the
    folder holds a checkpoint or is not such a run; refused when it needs training it cannot do."""
    from learner.runfiles import read_metrics

    files = [run_dir / n for n in ("config.toml", "metrics.csv", "untrained.json")]
    if any((run_dir / "checkpoints").glob("*.pt")) or not all(f.is_file() for f in files):
        return None
    try:
        saved = config_from_dict(tomllib.loads(files[0].read_text()))
        rows = [{k: _number(v) for k, v in r.items()} for r in read_metrics(files[1])]
        untrained = float(json.loads(files[2].read_text())["val_cost"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ConfigError(f"{run_dir}: a run without checkpoints whose files cannot be read ({exc})") from None
    if _without_epochs(saved, cfg) != _without_epochs(cfg, saved):
        raise ConfigError(f"{run_dir} was trained with another configuration than this study's "
                          "(--preset/--set/--batches/--batch-size differ); resume with the same options")
    if [int(r["epoch"]) for r in rows] != list(range(saved.train.epochs)) or cfg.train.epochs > saved.train.epochs:
        raise ConfigError(f"{run_dir} has no checkpoint to continue from ({len(rows)} of {cfg.train.epochs} epochs "
                          "in its metrics.csv)")
    return untrained, rows[: cfg.train.epochs]


def _number(text: str | None) -> float | int:
    """A metrics.csv value as the trainer wrote it: an int, a float, or NaN for an empty cell."""
    if text in ("", None):
        return float("nan")
    assert text is not None
    return int(text) if text.lstrip("-").isdigit() else float(text)


def _without_epochs(cfg: Config, other: Config) -> dict[str, Any]:
    """`cfg` as a study compares it with `other`: without the epochs, and without the precision
    where either says `auto` (a saved run records what `auto` resolved to on its machine)."""
    d = cfg.to_dict()
    d["train"].pop("epochs")
    if "auto" in (cfg.train.precision, other.train.precision):
        d["train"].pop("precision")
    return d


def _stop_workers(pool: ProcessPoolExecutor) -> None:
    """SIGTERM to every worker: each ends its run like Ctrl-C (a checkpoint) and fails its queued
    runs at once, so the pool's shutdown (leaving the `with`) waits only for those checkpoints."""
    for p in list(getattr(pool, "_processes", {}).values()):  # the executor keeps no public handle on them
        if p.is_alive():
            os.kill(p.pid, signal.SIGTERM)


_STOPPING = False  # a worker told to stop starts no further run of the queue
_PARENT: int | None = None  # a worker's parent, the study's process


def _interrupt_on_sigterm(worker: bool = False) -> None:
    """SIGTERM ends the study like Ctrl-C: the main process (and, through it, every worker), or a
    parallel worker's run (the trainer checkpoints on the way out), after which every run still
    queued for that worker returns at once, untrained."""
    def stop(signum: int, frame: Any) -> None:
        global _STOPPING
        _STOPPING = _STOPPING or worker
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)


def _worker_init() -> None:
    """A parallel worker: stops on SIGTERM (`_interrupt_on_sigterm`) and with its study's process."""
    global _PARENT
    _PARENT = os.getppid()
    setup_logging()  # a spawned worker starts with none: its runs' progress lines would be lost
    _interrupt_on_sigterm(worker=True)
    _term_with_parent()


def _term_with_parent() -> None:
    """Linux: SIGTERM to this worker when the study's process dies (even by SIGKILL), so an orphan
    checkpoints its run and stops instead of training on unwatched (not Linux: Ctrl-C and SIGTERM
    to the study still stop the workers)."""
    from common.process import pdeathsig_preexec

    pdeathsig_preexec()  # PR_SET_PDEATHSIG for this process, as for the launcher's children


def run_variants(configs: dict[str, Config], seeds: int, out: Path, val_sets: dict[str, Instances],
                 progress: bool = False, csv_name: str = "compare.csv", jobs: int = 1,
                 threads: int = 0) -> list[dict[str, Any]]:
    """Train every variant `seeds` times (run k of each with training seed base + k, so the same
    instances in the same order and the same budget) and validate each epoch on the variant's
    validation set. Runs already in `out` continue from their checkpoints (a study resumes where it
    stopped; finished runs are only read). `jobs` > 1: that many runs at once in worker processes,
    `threads` (0: all cores) shared among them; each run's result is its own, as if run alone.
    The rows of every run go to `out/csv_name`."""
    out.mkdir(parents=True, exist_ok=True)
    tasks = [(kind, k) for k in range(seeds) for kind in configs]
    results: dict[tuple[str, int], tuple[float, list[dict[str, Any]]]] = {}
    if jobs <= 1:
        for kind, k in tasks:
            results[kind, k] = train_one(seeded(configs[kind], k), out / f"{kind}-s{k}", val_sets[kind], progress)
            log.info("%s seed %d: val cost %.4f -> %.4f", kind, k, results[kind, k][0],
                     float(results[kind, k][1][-1]["val_cost"]) if results[kind, k][1] else float("nan"))
    else:
        cores = os.cpu_count() or 1
        share = max(1, (threads or cores) // jobs)
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(jobs, mp_context=ctx, initializer=_worker_init) as pool:
            futures = {pool.submit(train_one, seeded(configs[kind], k), out / f"{kind}-s{k}", val_sets[kind],
                                   False, share): (kind, k) for kind, k in tasks}
            try:
                for fut in as_completed(futures):
                    kind, k = futures[fut]
                    results[kind, k] = fut.result()
                    log.info("%s seed %d done", kind, k)
            except KeyboardInterrupt:  # Ctrl-C or SIGTERM here: each worker checkpoints its run and stops
                for pending in futures:
                    pending.cancel()
                _stop_workers(pool)
                raise
    rows: list[dict[str, Any]] = []
    for kind, k in tasks:
        untrained, metrics = results[kind, k]
        rows.append({"kind": kind, "seed": k, "epoch": -1, "episodes": 0, "val_cost": untrained})
        for r in metrics:
            rows.append({"kind": kind, "seed": k, "epoch": int(r["epoch"]),
                         "episodes": (int(r["epoch"]) + 1) * configs[kind].train.batches_per_epoch
                         * configs[kind].train.batch_size,
                         "val_cost": r["val_cost"], "train_cost": r["cost"], "baseline_cost": r["baseline_cost"],
                         **{c: r[c] for c in ("win_rate", "baseline_updates", "epoch_s", "advantage_std",
                                              "grad_norm", "grad_norm_max")}})
    with (out / csv_name).open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        w.writerows(rows)
    return rows


def run_comparison(preset: str, seeds: int, overrides: list[str], out: Path, val_size: int = 1000,
                   progress: bool = False, jobs: int = 1, threads: int = 0) -> list[dict[str, Any]]:
    """Quantum heads against their classical twin on one common validation set."""
    configs = head_configs(preset, overrides)
    val_set = generate(configs["quantum"].problem, val_size, stream_seed(configs["quantum"].train.seed, VAL_TAG))
    return run_variants(configs, seeds, out, {kind: val_set for kind in configs}, progress, jobs=jobs,
                        threads=threads)


def final_costs(rows: list[dict[str, Any]], kind: str) -> list[float]:
    """Each run's validation cost after its last epoch, by seed."""
    last: dict[int, tuple[int, float]] = {}
    for r in rows:
        if r["kind"] == kind and (int(r["seed"]) not in last or int(r["epoch"]) > last[int(r["seed"])][0]):
            last[int(r["seed"])] = (int(r["epoch"]), float(r["val_cost"]))
    return [v for _, (_, v) in sorted(last.items())]


def curve_means(rows: list[dict[str, Any]], kind: str) -> list[float]:
    """Each run's mean validation cost over its trained epochs (the area under its curve divided
    by the epochs, untrained point left out), by seed: lower means it got there faster."""
    by_seed: dict[int, list[float]] = {}
    for r in rows:
        if r["kind"] == kind and int(r["epoch"]) >= 0:
            by_seed.setdefault(int(r["seed"]), []).append(float(r["val_cost"]))
    return [statistics.fmean(v) for _, v in sorted(by_seed.items())]


def two_samples(va: list[float], vb: list[float]) -> dict[str, Any]:
    """mean(va) - mean(vb) with Welch's 95 % interval, Welch's t-test and the two-sided
    Mann-Whitney U test (with 4 values a side the smallest possible p is 0.029)."""
    from scipy import stats as st

    diff = statistics.fmean(va) - statistics.fmean(vb)
    out: dict[str, Any] = {"difference": diff}
    if len(va) > 1 and len(vb) > 1:
        se2a, se2b = statistics.variance(va) / len(va), statistics.variance(vb) / len(vb)
        se = (se2a + se2b) ** 0.5
        dof = (se2a + se2b) ** 2 / ((se2a ** 2 / (len(va) - 1) + se2b ** 2 / (len(vb) - 1)) or float("inf"))
        half = float(st.t.ppf(0.975, dof)) * se if se > 0 else 0.0
        out["difference_ci95"] = [diff - half, diff + half]
        out["welch_p"] = float(st.ttest_ind(va, vb, equal_var=False).pvalue) if se > 0 else 1.0
        out["mann_whitney_p"] = float(st.mannwhitneyu(va, vb, alternative="two-sided").pvalue)
    return out


def verdict(test: dict[str, Any], margin: float) -> str:
    """Non-inferiority of `a` against `b` (lower is better) from the 95 % interval of
    mean(a) - mean(b): "supported" when its upper end is below +margin (a is at worst `margin`
    worse), "contradicted" when its lower end is above 0 (a is worse, with 95 % confidence) and
    the interval reaches past the margin, "undecided" otherwise (too few runs, or too wide)."""
    if "difference_ci95" not in test:
        return "undecided"
    lo, hi = test["difference_ci95"]
    if hi < margin:
        return "supported"
    return "contradicted" if lo > 0 else "undecided"


def report(rows: list[dict[str, Any]], a: str = "quantum", b: str = "classical",
           margin_pct: float = 1.0) -> dict[str, Any]:
    """Kinds `a` and `b` compared: per-run final validation costs, curve means and baseline
    updates, mean and sd; both tested (`two_samples`), and the claim "`a` converges as well as or
    faster than `b`" judged (`verdict`) at a margin of `margin_pct` % of `b`'s mean final cost:
    on the final costs ("as well as") and on the curve means ("as fast as"). The claim as a whole
    is supported when both are, contradicted when either is, undecided otherwise."""
    out: dict[str, Any] = {}
    for kind in (a, b):
        v = final_costs(rows, kind)
        updates = {}
        for r in rows:
            if r["kind"] == kind and int(r["epoch"]) >= 0:
                updates[int(r["seed"])] = int(float(r["baseline_updates"]))
        out[kind] = {"final_val_cost": v, "mean": statistics.fmean(v), "sd": statistics.stdev(v) if len(v) > 1 else 0.0,
                     "curve_mean": curve_means(rows, kind),
                     "baseline_updates": [updates.get(s, 0) for s in sorted(updates)]}
    final = two_samples(out[a]["final_val_cost"], out[b]["final_val_cost"])
    out.update(final)
    margin = margin_pct / 100 * out[b]["mean"]
    speed = two_samples(out[a]["curve_mean"], out[b]["curve_mean"])
    judged = {"final": verdict(final, margin), "speed": verdict(speed, margin)}
    overall = ("contradicted" if "contradicted" in judged.values()
               else "supported" if set(judged.values()) == {"supported"} else "undecided")
    out["curve_mean_test"] = speed
    out["claim"] = {"statement": f"{a} heads converge as well as or faster than {b} heads",
                    "margin_pct": margin_pct, "margin": margin, **judged, "overall": overall}
    return out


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
                label=f"{labels[kind]} (mean ± sd of {len(seeds)})")
        ax.fill_between(xs, [m - s for m, s in mean.values()], [m + s for m, s in mean.values()],
                        color=colors[kind], alpha=0.15, linewidth=0)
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
    ap.add_argument("--threads", type=int, default=0, help="torch threads in all (0: all cores), shared by --jobs")
    ap.add_argument("--jobs", type=int, default=1, help="runs trained at once, in worker processes")
    ap.add_argument("--resume", action="store_true",
                    help="continue the study in --run-id where it stopped (finished runs are kept; "
                         "a larger --epochs extends every run)")
    ap.add_argument("--progress", action="store_true")
    return ap


def study_args(ap: argparse.ArgumentParser, argv: Sequence[str] | None) -> tuple[argparse.Namespace, list[str]]:
    """Parsed options (checked, threads set) and the config overrides they amount to."""
    a = ap.parse_args(argv)
    if a.seeds < 1:
        raise ConfigError("--seeds must be >= 1")
    if a.val_size < 1:
        raise ConfigError("--val-size must be >= 1")
    if a.jobs < 1:
        raise ConfigError(f"--jobs must be >= 1, got {a.jobs}")
    if a.resume and not a.run_id:
        raise ConfigError("--resume needs the --run-id of the study to continue")
    set_threads(a.threads)
    overrides = list(a.overrides)
    for flag, key in ((a.epochs, "train.epochs"), (a.batches, "train.batches_per_epoch"),
                      (a.batch_size, "train.batch_size")):
        if flag is not None:
            overrides.append(f"{key}={flag}")
    return a, overrides


def study_folder(a: argparse.Namespace, prefix: str, csv_name: str) -> Path:
    """The study's folder: a new one, or with --resume the existing one."""
    out = Path(a.runs_dir) / (a.run_id or f"{prefix}-{a.preset}-{time.strftime('%Y%m%d-%H%M%S')}")
    if a.resume:
        if not out.is_dir():
            raise ConfigError(f"no study to resume at {out}")
    elif (out / csv_name).exists() or any(out.glob("*/checkpoints")):
        raise ConfigError(f"{out} already holds a study; continue it with --resume or pick another --run-id")
    return out


DOC_COLUMNS = ["kind", "seed", "epoch", "val_cost", "baseline_updates"]


def write_docs(rows: list[dict[str, Any]], folder: Path, title: str) -> None:
    """`compare_heads.csv` (one row per kind, seed and epoch, DOC_COLUMNS; the untrained point is
    epoch -1 with 0 updates) and `compare_heads.png` in `folder`, for the docs."""
    folder.mkdir(parents=True, exist_ok=True)
    tmp = folder / "compare_heads.csv.tmp"
    with tmp.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(DOC_COLUMNS)
        for r in sorted(rows, key=lambda r: (KINDS.index(r["kind"]), int(r["seed"]), int(r["epoch"]))):
            updates = r.get("baseline_updates")
            w.writerow([r["kind"], int(r["seed"]), int(r["epoch"]), r["val_cost"],
                        int(float(updates)) if updates not in (None, "") else 0])
    tmp.replace(folder / "compare_heads.csv")
    plot(rows, folder / "compare_heads.png", title)


def main(argv: Sequence[str] | None = None) -> int:
    ap = build_parser()
    ap.add_argument("--margin", type=float, default=1.0,
                    help="non-inferiority margin of the verdict, in %% of the classical mean final cost")
    ap.add_argument("--docs", type=Path, default=None,
                    help="also write compare_heads.csv (kind, seed, epoch, val_cost, baseline_updates) "
                         "and compare_heads.png into this folder")
    a, overrides = study_args(ap, argv)
    if not 0 < a.margin < 100:
        raise ConfigError(f"--margin must be a percentage in (0, 100), got {a.margin}")
    out = study_folder(a, "compare", "compare.csv")
    print(f"comparison folder: {out}" + (" (resumed)" if a.resume else ""), flush=True)
    t0 = time.perf_counter()
    _interrupt_on_sigterm()
    try:
        rows = run_comparison(a.preset, a.seeds, overrides, out, a.val_size, a.progress, a.jobs, a.threads)
    except KeyboardInterrupt:
        print(f"stopped; every run checkpointed. Continue with: python -m launch.compare_heads --resume "
              f"--run-id {out.name} --runs-dir {a.runs_dir} (and the same options)")
        return 0
    title = f"{a.preset}: quantum vs classical encoder heads, {a.seeds} seeds"
    plot(rows, out / "compare.png", title)
    if a.docs is not None:
        write_docs(rows, a.docs, title)
    summary = summarize(rows)
    last = max(summary["quantum"])
    for kind in KINDS:
        m, s = summary[kind][last]
        m0, _ = summary[kind][-1]
        print(f"{kind:9s}: val cost {m0:.4f} untrained -> {m:.4f} ± {s:.4f} after {last + 1} epochs")
    rep = report(rows, margin_pct=a.margin)
    (out / "summary.json").write_text(json.dumps(rep, indent=1))
    for kind in KINDS:
        print(f"{kind:9s}: final {', '.join(f'{v:.4f}' for v in rep[kind]['final_val_cost'])}; "
              f"baseline updates {rep[kind]['baseline_updates']}")
    if "welch_p" in rep:
        lo, hi = rep["difference_ci95"]
        print(f"quantum - classical: {rep['difference']:+.4f} (95 % CI {lo:+.4f} .. {hi:+.4f}); "
              f"Welch p = {rep['welch_p']:.3f}, Mann-Whitney p = {rep['mann_whitney_p']:.3f}")
    claim = rep["claim"]
    print(f"claim \"{claim['statement']}\" at a {a.margin:g} % margin ({claim['margin']:.4f}): final cost "
          f"{claim['final']}, curve mean {claim['speed']}; overall {claim['overall']}")
    print(f"wrote {out / 'compare.csv'}, {out / 'compare.png'} and {out / 'summary.json'} "
          f"in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
