"""A training run on this machine: its folder (new or resumed), whether a resumed run has anything
left to do, and the serial run (the learner with an in-process actor: one process, no network).
The distributed run is `supervision/fleet.py`; the command line is `launch/local.py`."""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from common.config import Config, load_config
from common.device import resolve_device
from common.errors import CheckpointError, ConfigError
from common.rerun_log import Recorder, open_recording
from common.role import stop_on_signals
from common.wire import keys
from supervision.viewer import ViewerOptions, keep_serving, print_recording_hint, start_viewer

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RunRequest:
    """Which run to train: a new one (`preset`, `config_file`, `overrides`; its id `run_id` or one
    from the preset and the time) or, with `resume` (a run id or folder), an existing one with its
    saved configuration, `epochs` alone changing it (`resume_conflicts`: the options given beside
    `resume` that would change it, refused by name)."""

    runs_dir: Path
    run_id: str | None = None
    resume: str | None = None
    preset: str | None = None
    config_file: str | None = None
    overrides: tuple[str, ...] = ()
    epochs: int | None = None
    resume_conflicts: tuple[str, ...] = ()


def open_run_folder(req: RunRequest) -> tuple[str, Path, Config | None]:
    """(run id, run folder, configuration; None when resuming: the checkpoint's) of a new or resumed
    run; a bad value fails here, before any process starts."""
    if req.resume:
        run_dir = Path(req.resume) if Path(req.resume).is_dir() else Path(req.runs_dir) / req.resume
        keys.check_chunk(run_dir.name, "run id")  # the folder's name is the run id on the wire too
        if not (run_dir / "checkpoints").is_dir():
            raise ConfigError(f"no run to resume at {run_dir}")
        given = list(req.resume_conflicts)
        if req.run_id and req.run_id != run_dir.name:
            given.append(f"--run-id {req.run_id} (the run's id is {run_dir.name})")
        if given:
            raise ConfigError(f"--resume continues {run_dir.name} with its saved configuration; only --epochs may "
                              f"change (got {', '.join(given)})")
        return run_dir.name, run_dir, None
    cfg = load_config(req.preset, req.config_file, list(req.overrides))
    resolve_device(cfg.train.device)  # an absent device fails here, before any file or process
    run_id = keys.check_chunk(req.run_id or f"{cfg.preset}-{time.strftime('%Y%m%d-%H%M%S')}", "run id")
    run_dir = Path(req.runs_dir) / run_id
    if (run_dir / "checkpoints").exists():
        raise ConfigError(f"run {run_dir} exists; use --resume {run_id} or another --run-id")
    return run_id, run_dir, cfg


def already_complete(run_dir: Path, epochs: int | None) -> str | None:
    """What to say when a resumed run has nothing left to do (its epochs, or `epochs`, all done).
    A metrics.csv with fewer rows than the checkpoint holds (its last write refused by a full disk)
    is rewritten from the checkpoint first, as a resume that trains would."""
    from learner.checkpoint import load_checkpoint
    from learner.epoch_log import METRICS
    from learner.runfiles import read_metrics, write_metrics

    state = load_checkpoint(run_dir)
    done, total = int(state["epoch"]), int(state["config"]["train"]["epochs"]) if epochs is None else epochs
    if done < total:
        return None
    rows = list(state.get("metrics", []))
    if len(read_metrics(run_dir / "metrics.csv")) < len(rows):
        try:
            write_metrics(run_dir / "metrics.csv", rows, METRICS)
            log.info("metrics.csv lacked rows the checkpoint holds: rewritten (%d rows)", len(rows))
        except OSError as exc:
            raise CheckpointError(f"metrics.csv lacks rows the checkpoint holds and could not be rewritten: "
                                  f"{exc.strerror or exc}") from None
    return (f"run {run_dir.name} is complete: {done} of {total} epochs done; nothing to train. Extend it with "
            f"python -m launch.local --resume {run_dir} --epochs {done + 10} (or any count above {done})")


def run_serial(req: RunRequest, viewer_opts: ViewerOptions, progress: bool = True) -> int:
    """The learner with an in-process actor in this process; SIGTERM or Ctrl-C ends it after its
    step with a checkpoint (exit 0)."""
    from learner.sources import InProcessActor
    from learner.trainer import Trainer, attention_paths

    run_id, run_dir, cfg = open_run_folder(req)
    if cfg is None and (done := already_complete(run_dir, req.epochs)):
        print(done)
        return 0
    print(f"run folder: {run_dir}")
    viewer, mode, url = start_viewer(viewer_opts, Path(req.runs_dir))

    def recorder_for(cfg: Config) -> Recorder:
        return open_recording(run_id, "learner", mode, run_dir, url, send_blueprint=True,
                              attention=attention_paths(cfg), max_mb=viewer_opts.max_mb)

    if cfg is None:  # resuming
        extra = {"epochs": req.epochs} if req.epochs is not None else None
        trainer = Trainer.resume(run_dir, progress, extra, recorder_for)
        log.info("resuming %s at epoch %d, version %d", run_dir, trainer.core.epoch, trainer.core.version)
    else:
        trainer = Trainer(cfg, run_dir, progress, recorder=recorder_for(cfg))
    stop = threading.Event()  # SIGTERM or Ctrl-C: the loop ends after its step and checkpoints
    stop_on_signals(stop, "serial run")
    try:
        rows = trainer.run(source=InProcessActor(trainer.cfg, progress, stop=stop))
    finally:
        trainer.log.recorder.close()
    core = trainer.core
    if stop.is_set():
        print(f"stopped at epoch {core.epoch} (+{core.epoch_steps} steps), version {core.version}; checkpoint "
              f"written; continue with: python -m launch.local --resume {run_dir}")
        return 0
    keep_serving(viewer, viewer_opts)
    if rows:
        last = rows[-1]
        in_km = "" if last["val_cost_km"] is None else f" (= {last['val_cost_km']:.0f} km)"
        print(f"done: epoch {last['epoch']}, version {last['version']}, val cost {last['val_cost']:.4f}{in_km}")
    print(f"results in {run_dir} (config.toml, metrics.csv, checkpoints/)")
    print_recording_hint(run_dir, mode)
    return 0
