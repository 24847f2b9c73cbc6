"""The distributed run on this machine: the learner, N actors and (optionally) the QPU gateway as
child processes on loopback Zenoh, each with only the secrets its role needs (`plan_run`),
started in order and confirmed by their liveliness tokens, watched (`supervision/watch.py`) and
stopped. The command line is `launch/local.py`."""

from __future__ import annotations

import functools
import logging
import os
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import zenoh

from common.errors import ConfigError
from common.role import stopping_handler
from common.wire import keys
from common.wire.auth import ENV as SECRET_ENV
from common.wire.auth import IDENTITY_ENV, QPU, RunAuth, new_secret
from common.wire.protocol import LAYOUTS
from common.wire.session import free_port, open_session
from common.wire.signing import KEY_ENV, PUB_ENV, LearnerSigner
from supervision.children import Child, python_module, stop_all, wait_port
from supervision.gateway_cost import gateway_cost
from supervision.training_run import RunRequest, already_complete, open_run_folder
from supervision.viewer import ViewerOptions, keep_serving, print_recording_hint, start_viewer
from supervision.watch import Plan, RunFailed, Watch

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FleetOptions:
    """How the roles of a distributed run are started and watched: `actors` actor processes,
    `threads` torch threads each (0: the cores shared among the processes), the learner on
    `port` (0: a free one); a child that fails is restarted up to `max_restarts` times; the run
    ends with an error after `watchdog_s` without an actor, or when a role does not appear within
    `startup_timeout_s`; `gateway`: a QPU gateway too, the actors' quantum heads evaluated through
    it in `qpu_layout` with `qpu_shots` shots; `router`: a Zenoh router (common/wire/router.py) on
    the port, every role joining it in client mode instead of meeting the learner as peers; extra
    arguments per role."""

    actors: int
    threads: int = 0
    port: int = 0
    max_restarts: int = 3
    watchdog_s: float = 120.0
    startup_timeout_s: float = 120.0
    gateway: bool = False
    qpu_layout: str = "factorized"
    qpu_shots: int = 500
    learner_args: tuple[str, ...] = ()
    actor_args: tuple[str, ...] = ()
    gateway_args: tuple[str, ...] = ()
    router: bool = False

    def check(self) -> None:
        """ConfigError naming the first bad value."""
        if self.actors < 1:
            raise ConfigError(f"a distributed run needs --actors >= 1, got {self.actors}")
        if self.max_restarts < 0:
            raise ConfigError("--max-restarts must be >= 0")
        if not self.watchdog_s > 0:
            raise ConfigError(f"--watchdog must be > 0, got {self.watchdog_s!r}")
        if self.qpu_layout not in LAYOUTS:
            raise ConfigError(f"--qpu-layout must be one of {', '.join(LAYOUTS)}, got {self.qpu_layout!r}")
        if self.gateway and self.qpu_shots < 1:
            raise ConfigError(f"--qpu-shots must be >= 1, got {self.qpu_shots}")


def plan_run(req: RunRequest, fleet: FleetOptions, rerun_args: list[str], run_id: str, run_dir: Path) -> Plan:
    """The learner, the actors and (with `fleet.gateway`) the QPU gateway of a run, with their
    arguments and a fresh run secret in the learner's environment alone (never on a command line
    or on disk), the gateway its service's secret derived from it (so it can check its clients but
    speak for no actor to the learner), each actor only its own identity keys (so no actor can
    speak for another), and a fresh learner key pair: the private key to the learner alone, the
    public key to every role."""
    runs_dir, logs = run_dir.parent, run_dir / "logs"
    port = fleet.port or free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    threads = fleet.threads or max(1, (os.cpu_count() or 1) // (fleet.actors + 1))
    signer = LearnerSigner.new()
    secret = {SECRET_ENV: new_secret(), PUB_ENV: signer.public_hex}
    run_auth = RunAuth.from_text(secret[SECRET_ENV], "the run secret")

    def own(ident: str) -> dict[str, str]:  # an actor's environment: its own identity key, not the run secret
        return {SECRET_ENV: "", IDENTITY_ENV: run_auth.identity_text(ident), PUB_ENV: signer.public_hex}

    if req.resume:
        config = ["--resume"] + (["--epochs", str(req.epochs)] if req.epochs is not None else [])
    else:
        config = (["--preset", req.preset] if req.preset else []) + (["--config", req.config_file]
                                                                     if req.config_file else [])
        config += [x for o in req.overrides for x in ("--set", o)]
    router = Child("router", python_module("common.wire.router", "--listen", endpoint), logs / "router.log") \
        if fleet.router else None
    joins = ["--mode", "client", "--connect", endpoint] if router else ["--connect", endpoint]  # the others'
    learner = Child("learner", python_module("learner", "--run-id", run_id, "--runs-dir", str(runs_dir),
                                             *(joins if router else ["--listen", endpoint]), "--threads", str(threads),
                                             *config, *rerun_args, *fleet.learner_args), logs / "learner.log",
                    env={**secret, KEY_ENV: signer.private_hex})
    gateway = Child("gateway", python_module("qpu_gateway", "--run-id", run_id, *joins, "--runs-dir",
                                             str(runs_dir), *rerun_args, *fleet.gateway_args),
                    logs / "gateway.log", env={**secret, SECRET_ENV: run_auth.service_text(QPU)}) \
        if fleet.gateway else None
    qpu_args = ["--qpu-gateway", run_id, "--qpu-layout", fleet.qpu_layout, "--qpu-shots", str(fleet.qpu_shots)] \
        if fleet.gateway else []
    actors = [Child(f"a{i}", python_module("actors", "--run-id", run_id, "--actor-id", f"a{i}", *joins,
                                           "--threads", str(threads), "--join-timeout", str(fleet.startup_timeout_s),
                                           "--stats", str(run_dir / "actors" / f"a{i}.json"),
                                           "--runs-dir", str(runs_dir), *rerun_args, *qpu_args, *fleet.actor_args),
                    logs / f"a{i}.log", env=own(f"a{i}")) for i in range(fleet.actors)]
    return Plan(run_id, run_dir, port, threads, learner, actors, gateway, router)


def _start_learner(plan: Plan, timeout: float) -> None:
    """The router first when there is one (the learner then joins it), else the learner listening."""
    first = plan.router or plan.learner
    first.start()
    if not wait_port(plan.port, timeout, first):
        raise RunFailed(f"the {first.name} did not start listening on {plan.endpoint} "
                        f"(exit code {first.poll()}): {first.last_line()}")
    if plan.router is not None:
        plan.learner.start()


def _start_roles(plan: Plan, alive: set[str], timeout: float) -> None:
    """After the learner listens: its token, then the gateway, then the actors, each confirmed by
    its liveliness token."""
    learner_key = keys.alive(plan.run_id, "learner", "0")
    _wait_role(lambda: learner_key in alive, plan.learner, timeout, "the learner")
    if plan.gateway is not None:
        plan.gateway.start()
        gw_key = keys.alive(plan.run_id, "gateway", "0")
        _wait_role(lambda: gw_key in alive, plan.gateway, timeout, "the QPU gateway")
    for c in plan.actors:
        c.start()
    for c in plan.actors:
        key = keys.alive(plan.run_id, "actor", c.name)
        _wait_role(functools.partial(set.__contains__, alive, key), c, timeout, f"actor {c.name}")


def _stop_roles(plan: Plan) -> None:
    if plan.learner.running:
        log.info("stopping the learner (it writes a final checkpoint)")
        plan.learner.stop(timeout=120.0)
    stop_all([*plan.actors, *([plan.gateway] if plan.gateway is not None else [])], timeout=10.0)
    if plan.router is not None:  # last: the others' final words pass through it
        stop_all([plan.router], timeout=10.0)


def _wait_role(present: Callable[[], bool], child: Child, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if present():
            return
        if not child.running:
            raise RunFailed(f"{what} exited with code {child.poll()} before joining: {child.last_line()}")
        time.sleep(0.05)
    raise RunFailed(f"{what} did not appear on Zenoh within {timeout:.0f} s (log: {child.log_path})")


def run_distributed(req: RunRequest, fleet: FleetOptions, viewer_opts: ViewerOptions) -> int:
    """The learner and `fleet.actors` actors as child processes on loopback; see the module doc."""
    fleet.check()
    run_id, run_dir, cfg = open_run_folder(req)  # bad input fails before the viewer starts
    if cfg is None and (done := already_complete(run_dir, req.epochs)):
        print(done)
        return 0
    if fleet.gateway and cfg is not None:
        print(gateway_cost(cfg, fleet.qpu_layout, fleet.qpu_shots))
    viewer, mode, url = start_viewer(viewer_opts, Path(req.runs_dir))
    rerun_args = ["--rerun", mode, "--rerun-actors", ",".join(f"a{i}" for i in range(fleet.actors)),
                  "--rerun-max-mb", f"{viewer_opts.max_mb:g}"]
    plan = plan_run(req, fleet, rerun_args + (["--rerun-url", url] if url else []), run_id, run_dir)
    stop = threading.Event()
    handler = stopping_handler(stop)
    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    print(f"run folder: {plan.run_dir} (logs in {plan.run_dir / 'logs'})")
    where = f"router on {plan.endpoint}, the roles its clients" if plan.router else f"learner on {plan.endpoint}"
    print(f"{where}, {fleet.actors} actor(s){' + QPU gateway' if fleet.gateway else ''}, "
          f"{plan.threads} torch thread(s) per process")
    try:
        _start_learner(plan, fleet.startup_timeout_s)
        with open_session(connect=[plan.endpoint]) as session:
            alive: set[str] = set()

            def token(sample: zenoh.Sample) -> None:  # a role's liveliness token appeared or went
                (alive.add if sample.kind == zenoh.SampleKind.PUT else alive.discard)(str(sample.key_expr))

            sub = session.liveliness().declare_subscriber(keys.alive_all(plan.run_id), token, history=True)
            _start_roles(plan, alive, fleet.startup_timeout_s)
            learner_key = keys.alive(plan.run_id, "learner", "0")
            actor_prefix = keys.alive(plan.run_id, "actor")[:-1]  # the key of every actor's token, less its id
            rc = Watch(plan, fleet.max_restarts, fleet.watchdog_s, stop,
                       lambda: sum(1 for k in list(alive) if k.startswith(actor_prefix)),
                       lambda: learner_key in alive).run()
            sub.undeclare()
    finally:
        _stop_roles(plan)
        keep_serving(viewer, viewer_opts)
        for sig, old in previous.items():
            signal.signal(sig, old)
    print(f"results in {plan.run_dir} (config.toml, metrics.csv, checkpoints/, learner_stats.json, logs/)")
    print_recording_hint(plan.run_dir, mode)
    return rc
