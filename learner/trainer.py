"""A training run: the learner core, its epoch log and run folder, and the one training loop.

    Trainer(cfg, run_dir).run()                      # serial: the in-process actor
    Trainer(cfg, run_dir).run(source=ZenohSource(...))  # distributed: the actors over Zenoh

The loop (`Trainer.run`) is the same for both: the next admitted batch from the rollout source
(learner/sources.py), the core's update (learner/core.py), the step logged (learner/epoch_log.py);
every `batches_per_epoch` batches the epoch ends (norms recalibrated, the baseline rule, validation,
a metrics row, a checkpoint); checkpoints also every `checkpoint_every` versions and, whatever ended
the loop (done, a signal, Ctrl-C, an error), once more at the end.

Numeric guards: a step whose loss or gradient norm is not finite is skipped and counted
(`skipped_steps`); weights that are not finite are never checkpointed (nor published by the
distributed learner): the trainer restores the newest intact checkpoint's weights instead.
A checkpoint or metrics write that fails (disk full) is logged and counted; nothing written
before is touched, and the next epoch writes again. At the run's end a failed last write is tried
once more; if it fails again the run ends with a CheckpointError (one line, a non-zero exit) that
says what `--resume` will continue from, so that a run never looks finished while its end is unsaved.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch

from common.config import Config, config_from_dict
from common.errors import CheckpointError, ConfigError, QrouteError
from common.machine import describe
from common.model.policy import AttentionModel
from common.rerun_log import Recorder
from common.vrp.env import Instances, as_sets
from learner.checkpoint import load_checkpoint_with_path, remove_stale_temps, save_checkpoint
from learner.core import LearnerCore, validation_set
from learner.epoch_log import EpochLog
from learner.intake import finite_tree
from learner.runfiles import RunLock, write_atomic, write_json
from learner.sources import InProcessActor, RolloutSource

log = logging.getLogger(__name__)


class Trainer:
    """One run: `core` (policy, optimizer, baseline, update), `log` (metrics rows, Rerun, PNGs),
    the run folder (lock, config.toml, checkpoints) and the loop."""

    def __init__(self, cfg: Config, run_dir: str | Path, progress: bool = True, recorder: Recorder | None = None,
                 val_set: Instances | Sequence[Instances] | None = None, fresh: bool = True) -> None:
        """`fresh`: a new run (its weights from `train.init` when set); False: a resume, whose
        checkpoint is loaded next."""
        self.cfg = cfg
        self.run_dir = Path(run_dir)
        self.progress = progress
        self.core = LearnerCore(cfg, init=init_weights(cfg) if fresh else None)
        # the validation set (default: drawn from the run's seed, across sizes for a run across sizes);
        # the first instances of its middle size are drawn each epoch
        val = as_sets(val_set) if val_set is not None else validation_set(cfg)
        self.val_set = [b.to(self.core.device) for b in val]
        mid = self.val_set[len(self.val_set) // 2]
        show = mid.index(slice(0, min(4, mid.batch_size)))
        self.log = EpochLog(cfg, self.run_dir, recorder or Recorder(), show)
        self.resumed_from: Path | None = None  # the checkpoint a resumed trainer was loaded from
        self.save_failed = False  # the last checkpoint write failed (disk full): tried again at the run's end
        self.ending = False  # within an epoch end (an interrupt there keeps the checkpoint taken before it)
        self.source_state: dict[str, Any] = {}  # the rollout source's state from that checkpoint
        self.source: RolloutSource | None = None  # the source of the running (or last) loop
        self._lock = RunLock(self.run_dir)
        self.beat = Heartbeat(self.run_dir / "progress.json", cfg.train.batches_per_epoch, cfg.train.batch_size,
                              log_lines=not progress)

    # ------------------------------------------------------------------ the loop
    def run(self, epochs: int | None = None, source: RolloutSource | None = None,
            checkpoint_every: int | None = None) -> list[dict[str, Any]]:
        """Train until `epochs` epochs are done in total (default: the config's) on the batches of
        `source` (default: an in-process actor); checkpoint at each epoch end, every
        `checkpoint_every` versions (None: only then) and at the end, whatever ended the loop.
        Returns the metrics rows of the epochs run."""
        core = self.core
        total = self.cfg.train.epochs if epochs is None else epochs
        src = source if source is not None else InProcessActor(self.cfg, self.progress)
        self.source = src
        src.load_state_dict(self.source_state)
        self.open_run()
        rows: list[dict[str, Any]] = []
        last_ckpt, fresh = core.version, True
        try:
            src.open(core)
            while core.epoch < total and not src.stopped():
                if core.epoch_done():  # resumed from the checkpoint taken before an interrupted epoch end
                    self.log.begin(time.perf_counter(), new_epoch=False)
                    rows.append(self.end_epoch())
                    last_ckpt, fresh = core.version, True
                    continue
                r = src.next()
                if r is None:
                    continue
                if fresh:  # the epoch's clock starts with its first batch (not while actors start)
                    core.begin_epoch()
                    self.log.begin(r.started, new_epoch=core.epoch_steps == 0)
                    self.beat.begin(core.epoch_steps)
                    fresh = False
                s = core.update(r)
                src.after_step(r, s)
                if not s.skipped:
                    self.log.step(s, r.episodes, core.version)
                self.beat.step(core.epoch, core.epoch_steps + core.epoch_skips)
                if core.epoch_done():
                    rows.append(self.end_epoch())
                    last_ckpt, fresh = core.version, True
                elif checkpoint_every and core.version - last_ckpt >= checkpoint_every:
                    self.save()
                    last_ckpt = core.version
        finally:
            try:
                self._save_end(core.version != last_ckpt or src.stopped())
            finally:
                src.close()
                self.close_run()
        if self.save_failed or self.log.metrics_behind:
            what = " and ".join(w for w, bad in ((f"the checkpoint of version {core.version}", self.save_failed),
                                                 ("metrics.csv", self.log.metrics_behind)) if bad)
            raise CheckpointError(f"{what} could not be written at the run's end (disk full?); free space, then "
                                  f"--resume {self.run_dir} continues from the newest intact checkpoint")
        if rows:
            try:
                self.log.write_plots(core.policy, core.epoch, core.version)
            except OSError as exc:
                log.error("curves.png / routes.png not written: %s", exc.strerror or exc)
        return rows

    def _save_end(self, changed: bool) -> None:
        """The run's end: a checkpoint when the state changed since the last (or the last failed),
        metrics.csv again when its last write failed; none inside an interrupted epoch end."""
        if self.ending:  # interrupted in the epoch end: the state may be half-updated; no save
            log.info("stopped in the epoch end of epoch %d; the checkpoint taken before it stands "
                     "(a resume runs the epoch end, no further step)", self.core.epoch)
            return
        if changed or self.save_failed:
            self.save()  # the end's state, or another try of a save the disk refused
        if self.log.metrics_behind:
            self.log.write_metrics()

    def end_epoch(self) -> dict[str, Any]:
        """The epoch's bookkeeping: the core's epoch end, validation, the metrics row, a checkpoint.
        The version does not change, so actors keep sampling meanwhile."""
        core = self.core
        t = self.cfg.train
        rule = ("no rollout" if t.baseline == "exponential" else f"groups of {t.group_size}, no rollout"
                if t.baseline in ("group", "multistart") else f"{t.baseline} rule, {t.ttest_size:,} held instances")
        n_val = sum(b.batch_size for b in self.val_set)
        log.info("epoch %d: %d steps done; epoch end: the baseline (%s), validation on %d instances, a checkpoint%s",
                 core.epoch, core.epoch_steps, rule, n_val, self.beat.epoch_end_estimate())
        self.beat.epoch_end(core.epoch)
        self.save()  # the epoch's steps, before the epoch end changes the norms and the baseline
        self.ending = True
        win = core.end_epoch()
        val = core.validate(self.val_set)
        assert self.source is not None
        row = self.log.row(core.epoch, core.version, val, win, core.baseline.updates, core.epoch_skips,
                           self.source.epoch_extra())
        self.log.add(row, core.policy)
        core.next_epoch()
        self.save()  # the same version's file, now with the epoch ended
        self.ending = False
        self.source.after_epoch()
        self.beat.epoch_end_done()
        return row

    # ------------------------------------------------------------------ the run folder
    def open_run(self) -> None:
        """Take the run folder: its lock (a second learner is refused), stale temp files removed,
        config.toml written once."""
        self._lock.acquire()
        removed = remove_stale_temps(self.run_dir) + remove_stale_temps(self.run_dir / "checkpoints")
        if removed:
            log.info("removed %d temp file(s) left by an interrupted write", removed)
        path = self.run_dir / "config.toml"
        text = self.cfg.to_toml()  # a resumed run's own (its epochs extended, if they were)
        if not path.exists() or path.read_text() != text:
            try:
                write_atomic(path, text.encode())
            except OSError as exc:  # a full disk: the checkpoints hold the configuration too
                self.log.write_failures += 1
                log.error("config.toml not written (%s); the checkpoints hold the configuration", exc.strerror or exc)
        if self.resumed_from is not None:  # rows of epochs after the checkpoint (a crash in between) go
            self.log.write_metrics()
        if self.core.epoch < self.cfg.train.epochs:  # a finished run only read trains on no machine
            self.note_machine()

    def note_machine(self) -> None:
        """Append to `machines.json` the machine this part of the run trains on (model cards quote it)."""
        path = self.run_dir / "machines.json"
        try:
            parts = json.loads(path.read_text()) if path.exists() else []
            if not isinstance(parts, list):
                parts = []
        except (OSError, ValueError):
            parts = []
        parts.append({"started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "epoch": self.core.epoch,
                      "machine": describe(),
                      "precision": self.cfg.train.precision})
        try:
            write_json(path, parts)
        except OSError as exc:
            log.error("machines.json not written (%s)", exc.strerror or exc)

    def close_run(self) -> None:
        self._lock.release()

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        """Everything a checkpoint holds, every tensor on the CPU (a CUDA run's checkpoint loads anywhere)."""
        state = {**self.core.state_dict(), **self.log.state_dict(), "config": self.cfg.to_dict(),
                 "source": self.source.state_dict() if self.source is not None else self.source_state}
        return on_cpu(state)

    def save(self) -> Path | None:
        """A checkpoint of the current state, or None when it was refused (non-finite weights: the
        newest intact checkpoint's weights are restored) or failed to write (logged, counted)."""
        if not self.core.state_finite():
            self.refuse_nonfinite("checkpoint")
            return None
        best = self.log.best
        try:
            path = save_checkpoint(self.run_dir / "checkpoints", self.core.version, self.state_dict(),
                                   protect=[int(best["version"])] if best else [])
            self.save_failed = False
            return path
        except OSError as exc:
            self.save_failed = True
            self.log.write_failures += 1
            log.error("checkpoint of version %d not written (%s); the earlier checkpoints are intact",
                      self.core.version, exc.strerror or exc)
            return None

    def refuse_nonfinite(self, what: str) -> None:
        """Non-finite weights must reach no checkpoint and no publication: count, and restore the
        newest intact checkpoint's weights, optimizer and baseline (counters and version go on)."""
        self.core.count("nonfinite_weights")
        state, path = load_checkpoint_with_path(self.run_dir)
        log.error("non-finite weights at version %d: no %s; restored the weights of %s", self.core.version, what,
                  path.name)
        self.core.restore_weights(state)

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.core.load_state_dict(state)
        self.log.load_state_dict(state, self.core.epoch, self.core.epoch_steps)
        self.source_state = source_state(state)

    @classmethod
    def resume(cls, run_dir: str | Path, progress: bool = True, overrides: dict[str, Any] | None = None,
               recorder_for: Callable[[Config], Recorder] | None = None,
               val_set: Instances | Sequence[Instances] | None = None) -> Trainer:
        """Continue a run from its newest intact checkpoint (same config, RNG, optimizer and
        baseline); metrics.csv is rewritten from the rows the checkpoint holds. `recorder_for`
        makes the Rerun recorder once the run's configuration is known; `val_set`: the one the
        run was started with when it was not the run's own (a study's common set)."""
        run_dir = Path(run_dir)
        state, path = load_checkpoint_with_path(run_dir)
        data = state["config"]
        if overrides:
            data = {**data, "train": {**data["train"], **overrides}}
        cfg = config_from_dict(data)
        trainer = cls(cfg, run_dir, progress, recorder=recorder_for(cfg) if recorder_for else None,
                      val_set=val_set, fresh=False)
        trainer.load_state_dict(state)
        trainer.resumed_from = path
        return trainer


def on_cpu(obj: Any) -> Any:
    """`obj` (nested dicts and lists) with every tensor on the CPU."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, dict):
        return {k: on_cpu(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(on_cpu(v) for v in obj)
    return obj


def source_state(state: dict[str, Any]) -> dict[str, Any]:
    """The rollout source's part of a checkpoint; checkpoints from before the sources had one kept
    the serial sampler under `rng` and the distributed learner's counters under `extra`."""
    if "source" in state:
        return dict(state["source"])
    old = dict(state.get("extra", {}).get("learner", {}))
    if "sampler" in state.get("rng", {}):
        old["sampler"] = state["rng"]["sampler"]
    if "epoch_dropped_base" in state.get("extra", {}):
        old["epoch_base"] = state["extra"]["epoch_dropped_base"]
    return old


def attention_paths(cfg: Config) -> list[str]:
    """The `attention/...` entity paths the trainer logs (for the viewer's blueprint): per encoder
    layer, the classical heads then the quantum heads (MultiHeadAttention.head_kinds)."""
    kinds = ["classical"] * cfg.model.classical_heads + ["quantum"] * cfg.model.quantum_heads
    return [f"layer{k}/{h:02d}-{kind}" for k in range(cfg.model.encoder_layers) for h, kind in enumerate(kinds)]


def init_weights(cfg: Config) -> dict[str, Any] | None:
    """The policy weights of `cfg.train.init` (None when unset), checked against `cfg`: the same
    problem kind and model (parameter shapes) and finite values; ConfigError in one line if not.

    One transfer across kinds: a CVRP model starts an SDVRP run of the same model settings. The
    SDVRP model is the CVRP one plus the projection of each customer's remaining demand into the
    decoder's keys, values and logits (Kool et al.'s SDVRP model, `model.dynamic_demand`); that
    projection starts at zero, so the SDVRP policy starts as the CVRP policy (the same logits in
    every state) and learns to use the remaining demand from there."""
    if not cfg.train.init:
        return None
    try:
        state, path = load_checkpoint_with_path(cfg.train.init)
        other = config_from_dict(state["config"])
    except QrouteError as exc:
        raise ConfigError(f"train.init: {exc}") from None
    if not finite_tree(state["model"]):
        raise ConfigError(f"train.init: {path} holds non-finite weights")
    if (other.problem.kind, cfg.problem.kind) == ("cvrp", "sdvrp") and cfg.dynamic_demand \
            and not other.dynamic_demand and dataclasses.asdict(other.model) == dataclasses.asdict(cfg.model):
        target = AttentionModel(cfg).state_dict()
        weights = dict(state["model"])
        missing, extra = set(target) - set(weights), set(weights) - set(target)
        if missing != {"project_dynamic.weight"} or extra:
            raise ConfigError(f"train.init: {path} is a CVRP model that does not extend to this SDVRP one "
                              f"(missing {sorted(missing)}, extra {sorted(extra)})")
        weights["project_dynamic.weight"] = torch.zeros_like(target["project_dynamic.weight"])
        log.info("initial weights from %s (version %d, preset %s), a CVRP model: the remaining-demand projection "
                 "starts at zero", path, int(state.get("version", 0)), other.preset)
        return weights
    if other.model_hash() != cfg.model_hash():
        mine, theirs = dataclasses.asdict(cfg.model), dataclasses.asdict(other.model)
        diff = [f"model.{k} {theirs[k]!r} (this run: {v!r})" for k, v in mine.items() if theirs.get(k) != v]
        if other.problem.kind != cfg.problem.kind:
            diff.insert(0, f"problem.kind {other.problem.kind!r} (this run: {cfg.problem.kind!r})")
        raise ConfigError(f"train.init: {path} holds another model: {'; '.join(diff)}")
    log.info("initial weights from %s (version %d, preset %s)", path, int(state.get("version", 0)), other.preset)
    return dict(state["model"])


class Heartbeat:
    """The run's progress for whoever watches it: `progress.json` (epoch, batches done, the rate,
    the time left, the phase), rewritten at most every `every` seconds and at each phase change
    (launch.local's distributed supervisor prints it), and a log line every `log_every` seconds
    when no progress bar shows it. The epoch end's estimate is the previous epoch end's duration."""

    def __init__(self, path: Path, batches: int, batch_size: int, log_lines: bool, every: float = 2.0,
                 log_every: float = 30.0) -> None:
        self.path, self.batches, self.batch_size = path, batches, batch_size
        self.log_lines, self.every, self.log_every = log_lines, every, log_every
        self._t0 = self._written = self._logged = 0.0
        self._first = 0  # batches already done when this epoch's clock started (a resumed epoch)
        self._end_t0: float | None = None
        self.last_epoch_end_s: float | None = None

    def begin(self, done: int) -> None:
        self._t0 = self._logged = time.monotonic()
        self._first = done

    def step(self, epoch: int, done: int) -> None:
        now = time.monotonic()
        if now - self._written < self.every and done < self.batches:
            return
        rate = (done - self._first) / max(1e-9, now - self._t0)  # batches per second
        left = (self.batches - done) / rate if rate > 0 else None
        self._write({"phase": "training", "epoch": epoch, "batches_done": done, "batches": self.batches,
                     "instances_per_s": rate * self.batch_size, "epoch_left_s": left,
                     "epoch_end_s": self.last_epoch_end_s})
        if self.log_lines and now - self._logged >= self.log_every:
            self._logged = now
            log.info("%s: epoch %d: %d/%d batches, %.0f inst/s, about %s left in the epoch", self.path.parent.name,
                     epoch, done, self.batches, rate * self.batch_size, "?" if left is None else f"{left:.0f} s")

    def epoch_end_estimate(self) -> str:
        return "" if self.last_epoch_end_s is None else f" (the last took {self.last_epoch_end_s:.0f} s)"

    def epoch_end(self, epoch: int) -> None:
        self._end_t0 = time.monotonic()
        self._write({"phase": "epoch end", "epoch": epoch, "batches_done": self.batches, "batches": self.batches,
                     "epoch_end_s": self.last_epoch_end_s})

    def epoch_end_done(self) -> None:
        if self._end_t0 is not None:
            self.last_epoch_end_s = time.monotonic() - self._end_t0
            self._end_t0 = None

    def _write(self, data: dict[str, Any]) -> None:
        self._written = time.monotonic()
        try:
            write_json(self.path, {**data, "time": time.time()})
        except OSError:  # progress is a courtesy: a full disk must not stop training
            pass
