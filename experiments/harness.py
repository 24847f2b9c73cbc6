"""Training a study's runs: each variant of a configuration over seeds, one run per (variant, seed)
in worker processes (`--jobs`), resumable, on one common validation set; workers that stop with
their study and checkpoint on the way out."""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
import multiprocessing
import os
import signal
import threading
import tomllib
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

from common.config import PRESETS, Config, config_from_dict, load_config
from common.errors import ConfigError, setup_logging
from common.threads import set_threads
from common.vrp import Instances, generate, stream_seed
from common.wire.protocol import Stream

log = logging.getLogger(__name__)


KINDS = ("quantum", "classical")


COLUMNS = ["kind", "seed", "epoch", "episodes", "val_cost", "train_cost", "baseline_cost", "win_rate",
           "baseline_updates", "epoch_s", "advantage_std", "grad_norm", "grad_norm_max"]


VAL_TAG = Stream.COMPARE_VAL  # seed-stream tag of the common validation set
ValSet = Instances | Sequence[Instances]
"""A run's validation set: one batch, or batches of several sizes (`learner.core.validation_set`)."""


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


def train_one(cfg: Config, run_dir: Path, val_set: ValSet, progress: bool = False,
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


def _train_one(cfg: Config, run_dir: Path, val_set: ValSet, progress: bool, threads: int | None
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


def interrupt_on_sigterm(worker: bool = False) -> None:
    """SIGTERM ends the study like Ctrl-C: the main process (and, through it, every worker), or a
    parallel worker's run (the trainer checkpoints on the way out), after which every run still
    queued for that worker returns at once, untrained."""
    def stop(signum: int, frame: Any) -> None:
        global _STOPPING
        _STOPPING = _STOPPING or worker
        if worker and _PARENT is not None and os.getppid() != _PARENT and not _EXIT_ARMED:
            _exit_later()  # an orphan: whatever the signal interrupts (a run, the pool's loop, the exit), it ends
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)


ORPHAN_GRACE_S = 30.0  # an orphaned worker's time to checkpoint its run before it exits regardless
_EXIT_ARMED = False  # an orphan's exit timer is running


def _exit_later() -> None:
    """os._exit(0) in ORPHAN_GRACE_S seconds: the run's checkpoint is written by then (the trainer's
    `finally`), and a worker interrupted outside a run (between two, or in the interpreter's exit
    with its parent's pipes gone) does not hang on as an orphan."""
    global _EXIT_ARMED
    _EXIT_ARMED = True
    timer = threading.Timer(ORPHAN_GRACE_S, os._exit, args=(0,))
    timer.daemon = True
    timer.start()


def _worker_init() -> None:
    """A parallel worker: stops on SIGTERM (`interrupt_on_sigterm`) and with its study's process."""
    global _PARENT
    _PARENT = os.getppid()
    setup_logging()  # a spawned worker starts with none: its runs' progress lines would be lost
    interrupt_on_sigterm(worker=True)
    _term_with_parent()


def _term_with_parent() -> None:
    """Linux: SIGTERM to this worker when the study's process dies (even by SIGKILL), so an orphan
    checkpoints its run and stops instead of training on unwatched (not Linux: Ctrl-C and SIGTERM
    to the study still stop the workers)."""
    from common.process import pdeathsig_preexec

    pdeathsig_preexec()  # PR_SET_PDEATHSIG for this process, as for the launcher's children


def run_variants(configs: dict[str, Config], seeds: int, out: Path, val_sets: Mapping[str, ValSet],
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
