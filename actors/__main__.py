"""The actor role: sample episodes under the learner's newest policy and its baseline policy.

    python -m actors --run-id RUN --actor-id a0 [--connect tcp/127.0.0.1:7447]
                     [--preset P] [--config FILE] [--set section.field=value ...]

Without --preset/--config/--set the actor adopts the configuration the learner publishes with its
weights; with them, its model must match the learner's (checked by hash). It stops when the
learner goes away, on SIGTERM, or after --max-batches.
"""

from __future__ import annotations

import argparse
import logging
import os
import threading
from collections.abc import Callable, Sequence
from pathlib import Path

from common.config import PRESETS, load_config
from common.errors import ConfigError, require_positive, run_main
from common.quantum.remote import GatewayClient, JobOptions, add_qpu_args
from common.rerun_log import actor_ids, add_rerun_args, open_recording
from common.role import start_role, stop_on_signals
from common.wire.auth import QPU, add_auth_args
from common.wire.keys import check_chunk
from common.wire.session import DEFAULT_PORT, add_zenoh_args, session_from_args
from common.wire.signing import add_signing_args, verifier_from

log = logging.getLogger("actors")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m actors", description=__doc__.split("\n\n")[0])
    ap.add_argument("--run-id", required=True)
    ap.add_argument("--actor-id", default=None, help="default: the identity key's id, else a<pid>")
    ap.add_argument("--incarnation", type=int, default=None,
                    help="restart counter (default: from the pid and clock, unique per start)")
    ap.add_argument("--preset", default=None, help=f"one of {', '.join(sorted(PRESETS))}")
    ap.add_argument("--config", default=None)
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.FIELD=VALUE")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--max-inflight", type=int, default=1, help="unacknowledged batches before waiting")
    ap.add_argument("--max-batches", type=int, default=None, help="stop after this many batches")
    ap.add_argument("--weights-every", type=int, default=1, help="load new weights at most every K batches")
    ap.add_argument("--join-timeout", type=float, default=60.0, help="seconds to wait for the learner's weights")
    ap.add_argument("--learner-timeout", type=float, default=120.0,
                    help="seconds the learner may be out of reach (a partition, a restart) before the actor stops; "
                         "meanwhile it keeps its weights and sends nothing (default 120)")
    ap.add_argument("--stats", default=None, help="write the actor's counters as JSON here on exit")
    ap.add_argument("--runs-dir", default="runs", help="where the run's folder is (for the Rerun recording)")
    ap.add_argument("--route-every", type=int, default=10, help="log the latest sampled route every K batches")
    add_qpu_args(ap)
    add_rerun_args(ap)
    add_zenoh_args(ap)
    add_auth_args(ap, identity=True)
    add_signing_args(ap, "actor")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    from actors.worker import Actor, ActorOptions, write_stats

    args = build_parser().parse_args(argv)
    args.actor_id_given = args.actor_id is not None
    args.actor_id = args.actor_id or f"a{os.getpid()}"
    check_chunk(args.actor_id, "actor id")
    require_positive(args, "max_inflight", "weights_every", "join_timeout", "route_every", "learner_timeout")
    auth = start_role(args, "actor", args.threads).auth
    if auth.identity is not None and args.actor_id != auth.identity:
        if args.actor_id_given:
            raise ConfigError(f"--actor-id {args.actor_id} but the identity key is {auth.identity!r}'s")
        args.actor_id = auth.identity  # an actor given its own key speaks as that identity
    learner_key = verifier_from(args.learner_pubkey)
    if learner_key is None and auth.identity is not None:
        raise ConfigError(f"actor {args.actor_id}: with its own identity key an actor checks the learner's weights and "
                          "acks by the learner's signature: give --learner-pubkey (or $QROUTE_LEARNER_PUBKEY)")
    if learner_key is None and auth.enabled:
        log.warning("actor %s: no learner public key: weights and acks are believed on the run tag alone",
                    args.actor_id)
    cfg = load_config(args.preset, args.config,
                      args.overrides) if (args.preset or args.config or args.overrides) else None
    if not args.connect:
        args.connect = [f"tcp/127.0.0.1:{DEFAULT_PORT}"]
    incarnation = args.incarnation if args.incarnation is not None \
        else (os.getpid() << 20) ^ int.from_bytes(os.urandom(3))
    opts = ActorOptions(args.run_id, args.actor_id, incarnation, args.max_inflight, join_timeout=args.join_timeout,
                        max_batches=args.max_batches, weights_every=args.weights_every, route_every=args.route_every,
                        learner_timeout=args.learner_timeout)
    with session_from_args(args) as session:
        gateway_for = None
        if args.qpu_gateway:
            qpu_run = check_chunk(args.qpu_gateway, "run id")

            def gateway_for(orientation: str, cancel: threading.Event,
                            on_progress: Callable[[int, int, float], None] | None) -> GatewayClient:
                log.info("quantum heads through the QPU gateway of run %s (%s, %s, %d shots)", qpu_run, args.qpu_layout,
                         orientation, args.qpu_shots)
                return GatewayClient(session, qpu_run, JobOptions(args.qpu_layout, orientation, args.qpu_shots,
                                                                  timeout_s=args.qpu_timeout),
                                     auth.for_service(QPU).for_identity(args.actor_id), args.actor_id, cancel,
                                     on_progress)
        recorder = open_recording(args.run_id, f"actor-{args.actor_id}", args.rerun,
                                  Path(args.runs_dir) / args.run_id, args.rerun_url,
                                  actors=actor_ids(args.rerun_actors), max_mb=args.rerun_max_mb)
        actor = Actor(session, opts, cfg, gateway_for, auth, recorder, learner_key)
        stop_on_signals(actor.stop, f"actor {args.actor_id}")
        try:
            rc = actor.run()
        finally:
            actor.recorder.close()
            if args.stats:
                write_stats(Path(args.stats), actor.stats())
    return rc


if __name__ == "__main__":
    raise SystemExit(run_main(main))
