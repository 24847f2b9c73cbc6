"""The learner role: REINFORCE updates from the actors' rollout batches, weights published over Zenoh.

    python -m learner --run-id RUN [--preset P] [--config FILE] [--set section.field=value ...]
                      [--listen tcp/127.0.0.1:7447] [--connect ENDPOINT] [--resume]

It ends by itself when the configured epochs are done; SIGTERM or Ctrl-C writes a final
checkpoint and exits 0. Files: runs/<run>/ (config.toml, metrics.csv, checkpoints/, learner_stats.json).
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Sequence
from pathlib import Path

from common.config import Config, add_config_args, load_config, overrides_from_args
from common.errors import ConfigError, require_positive, run_main
from common.rerun_log import Recorder, actor_ids, add_rerun_args, open_recording
from common.role import start_role, stop_on_signals
from common.vrp.generate import km_per_unit
from common.wire.auth import add_auth_args
from common.wire.session import DEFAULT_PORT, add_zenoh_args, session_from_args
from common.wire.signing import add_signing_args, signer_from

log = logging.getLogger("learner")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m learner", description=__doc__.split("\n\n")[0])
    ap.add_argument("--run-id", required=True)
    ap.add_argument("--runs-dir", default="runs")
    ap.add_argument("--resume", action="store_true", help="continue the run from its newest checkpoint")
    add_config_args(ap)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--publish-every", type=int, default=1, help="publish weights every K versions")
    ap.add_argument("--checkpoint-every", type=int, default=100, help="checkpoint every K versions")
    ap.add_argument("--progress", action="store_true", help="a progress bar per epoch")
    add_rerun_args(ap)
    add_zenoh_args(ap)
    add_auth_args(ap)
    add_signing_args(ap, "learner")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    from learner.distributed import SourceOptions, ZenohSource, write_stats
    from learner.trainer import Trainer, attention_paths

    args = build_parser().parse_args(argv)
    require_positive(args, "publish_every", "checkpoint_every")
    role = start_role(args, "learner", args.threads)
    run_id = role.run_id
    run_dir = Path(args.runs_dir) / run_id

    def recorder_for(cfg: Config) -> Recorder:
        return open_recording(run_id, "learner", args.rerun, run_dir, args.rerun_url, send_blueprint=True,
                              attention=attention_paths(cfg), actors=actor_ids(args.rerun_actors),
                              max_mb=args.rerun_max_mb)

    if args.resume:
        extra = {"epochs": args.epochs} if args.epochs is not None else None
        trainer = Trainer.resume(run_dir, False, extra, recorder_for)
        log.info("resumed %s at epoch %d (+%d steps), version %d from %s", run_dir, trainer.core.epoch,
                 trainer.core.epoch_steps, trainer.core.version, trainer.resumed_from)
    else:
        if (run_dir / "checkpoints").exists():
            raise ConfigError(f"run {run_dir} exists; use --resume or another --run-id")
        cfg = load_config(args.preset, args.config, overrides_from_args(args))
        trainer = Trainer(cfg, run_dir, args.progress, recorder=recorder_for(cfg))
    if not args.listen:
        args.listen = [f"tcp/127.0.0.1:{DEFAULT_PORT}"]
    core = trainer.core
    with session_from_args(args) as session:
        signer = signer_from(args.learner_key)
        if signer is None and role.auth.enabled:
            log.warning("learner: no signing key: weights and acks carry the run tag only, which every holder of "
                        "the run secret can forge (launch.local hands a key out; set --learner-key)")
        source = ZenohSource(trainer.cfg, session, run_id, role.auth, trainer.refuse_nonfinite,
                             SourceOptions(args.publish_every, signer=signer))
        stop_on_signals(source.stop, "learner")
        log.info("learner of run %s: version %d, listening on %s", run_id, core.version, args.listen)
        try:
            rows = trainer.run(source=source, checkpoint_every=args.checkpoint_every)
        finally:  # the counters are written however the run ended
            trainer.log.recorder.close()
            try:
                write_stats(run_dir / "learner_stats.json", trainer, source)
            except OSError as exc:
                log.error("learner_stats.json not written: %s", exc.strerror or exc)
    c = source.counts()
    log.info("stopped at epoch %d, version %d: %d batches accepted, %d stale, %d duplicates, rejected %s, "
             "%d steps skipped", core.epoch, core.version, c["accepted"], c["dropped_stale"], c["duplicates"],
             c["rejected"] or "none", c["skipped_steps"])
    if rows:
        km = km_per_unit(trainer.cfg.problem)
        in_km = f" (= {km * rows[-1]['val_cost']:.0f} km)" if km != 1.0 else ""
        print(f"done: epoch {rows[-1]['epoch']}, version {rows[-1]['version']}, "
              f"val cost {rows[-1]['val_cost']:.4f}{in_km}")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
