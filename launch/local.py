"""Start a training run on this machine.

    python -m launch.local --actors N [--preset P] [--epochs E] [--set section.field=value ...]

`--actors 0` (or `--serial`) runs the learner with an in-process actor: one process, no network.
`--actors N` (N >= 1) starts the learner and N actor processes talking Zenoh on 127.0.0.1
(multicast scouting off), with a fresh run secret in the learner's environment that seals every
message (common/wire/auth.py; each actor gets only its own identity key derived from it); prints
each epoch as the learner finishes it; restarts actors that exit while the learner lives
(failures bounded by --max-restarts, with backoff) and the QPU gateway likewise; ends the run
with an error when no actor has been alive for --watchdog seconds; ends by itself when the epochs
are done. Ctrl-C / SIGTERM: the learner writes a final checkpoint,
every child stops, exit 0. `--resume RUN` continues a run in either mode.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from common.config import add_config_args, overrides_from_args
from common.errors import ConfigError, run_main
from common.process import survive_full_disk
from common.rerun_log import RECORDING_MAX_MB
from common.threads import set_threads
from common.wire.protocol import LAYOUTS
from supervision.fleet import FleetOptions, run_distributed
from supervision.training_run import RunRequest, run_serial
from supervision.viewer import ViewerOptions


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m launch.local", description=__doc__.split("\n\n")[0])
    ap.add_argument("--actors", type=int, default=0, help="number of actor processes (0: serial)")
    ap.add_argument("--serial", action="store_true", help="same as --actors 0")
    add_config_args(ap)
    ap.add_argument("--run-id", default=None)
    ap.add_argument("--runs-dir", default="runs")
    ap.add_argument("--resume", default=None, metavar="RUN", help="continue a run (its id or folder)")
    ap.add_argument("--threads", type=int, default=0,
                    help="torch threads per process (0: the cores shared among the processes)")
    ap.add_argument("--no-progress", action="store_true")
    r = ap.add_argument_group("rerun (default: runs/<run>/recording*.rrd)")
    m = r.add_mutually_exclusive_group()
    m.add_argument("--viewer", action="store_true", help="spawn the native Rerun viewer and stream to it")
    m.add_argument("--serve", action="store_true", help="serve the web viewer (bound to --rerun-bind)")
    m.add_argument("--rerun-connect", default=None, metavar="URL", help="stream to a viewer you already run")
    m.add_argument("--no-rerun", action="store_true", help="log nothing to Rerun")
    r.add_argument("--rerun-bind", default="127.0.0.1", help="address the served viewer binds to")
    r.add_argument("--web-port", type=int, default=9090, help="--serve: web viewer port")
    r.add_argument("--rerun-max-mb", type=float, default=RECORDING_MAX_MB,
                   help="size limit of each role's saved recording (default %(default)s MB): past it scalars only")
    g = ap.add_argument_group("distributed mode (--actors >= 1)")
    g.add_argument("--port", type=int, default=0, help="the learner's loopback port (0: a free one)")
    g.add_argument("--max-restarts", type=int, default=3,
                   help="failed exits per actor (or gateway) restarted before giving up on it")
    g.add_argument("--watchdog", type=float, default=120.0,
                   help="end the run with an error when no actor has been alive for this many seconds")
    g.add_argument("--startup-timeout", type=float, default=120.0, help="seconds for each role to appear")
    g.add_argument("--actor-arg", action="append", default=[], metavar="ARG", help="extra argument for actors")
    g.add_argument("--gateway", action="store_true",
                   help="also start the QPU gateway; actors evaluate their quantum heads through it")
    g.add_argument("--gateway-arg", action="append", default=[], metavar="ARG", help="extra argument for the gateway")
    g.add_argument("--qpu-layout", default="factorized", choices=LAYOUTS,
                   help="with --gateway: the actors' circuit layout (factorized: O(n) circuits per head, the "
                        "fast default; line6: the paper's pair circuits, O(n^2))")
    g.add_argument("--qpu-shots", type=int, default=500, help="with --gateway: shots per circuit")
    g.add_argument("--learner-arg", action="append", default=[], metavar="ARG", help="extra argument for the learner")
    g.add_argument("--router", action="store_true",
                   help="start a Zenoh router on --port and have every role join it in client mode (the topology "
                        "of a run across machines, on loopback)")
    return ap


def run_request(args: argparse.Namespace) -> RunRequest:
    """The run the options name; with --resume, the options that would change its saved
    configuration are named in `resume_conflicts` (refused when the folder is opened)."""
    conflicts = [flag for flag, value in (("--preset", args.preset), ("--config", args.config),
                                          ("--set", args.overrides), ("--batches", args.batches),
                                          ("--batch-size", args.batch_size), ("--seed", args.seed)) if value]
    return RunRequest(Path(args.runs_dir), args.run_id, args.resume, args.preset, args.config,
                      tuple(overrides_from_args(args)), args.epochs, tuple(conflicts) if args.resume else ())


def viewer_options(args: argparse.Namespace) -> ViewerOptions:
    mode = ("none" if args.no_rerun else "connect" if args.rerun_connect else "serve" if args.serve
            else "spawn" if args.viewer else "save")
    return ViewerOptions(mode, args.rerun_connect, args.rerun_bind, args.web_port, args.rerun_max_mb)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.actors < 0:
        raise ConfigError("--actors must be >= 0")
    if not args.watchdog > 0:
        raise ConfigError(f"--watchdog must be > 0, got {args.watchdog!r}")
    survive_full_disk()
    req, viewer = run_request(args), viewer_options(args)
    if args.actors > 0 and not args.serial:
        fleet = FleetOptions(args.actors, args.threads, args.port, args.max_restarts, args.watchdog,
                             args.startup_timeout, args.gateway, args.qpu_layout, args.qpu_shots,
                             tuple(args.learner_arg), tuple(args.actor_arg), tuple(args.gateway_arg), args.router)
        return run_distributed(req, fleet, viewer)
    set_threads(args.threads)
    return run_serial(req, viewer, progress=not args.no_progress)


if __name__ == "__main__":
    raise SystemExit(run_main(main))
