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
import contextlib
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import zenoh

from common.config import Config, add_config_args, load_config, overrides_from_args
from common.device import resolve_device
from common.errors import CheckpointError, ConfigError, run_main
from common.process import survive_full_disk
from common.rerun_log import Recorder, open_recording
from common.role import stop_on_signals, stopping_handler
from common.threads import set_threads
from common.wire import keys
from common.wire.auth import ENV as SECRET_ENV
from common.wire.auth import IDENTITY_ENV, QPU, RunAuth, new_secret
from common.wire.protocol import LAYOUTS
from common.wire.session import free_port, open_session
from common.wire.signing import KEY_ENV, PUB_ENV, LearnerSigner
from supervision.children import Child, python_module, stop_all, wait_port
from supervision.gateway_cost import gateway_cost
from supervision.watch import Plan, RunFailed, Watch

log = logging.getLogger("launch.local")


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
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    from learner.sources import InProcessActor
    from learner.trainer import Trainer, attention_paths

    a = build_parser().parse_args(argv)
    if a.actors < 0:
        raise ConfigError("--actors must be >= 0")
    if not a.watchdog > 0:
        raise ConfigError(f"--watchdog must be > 0, got {a.watchdog!r}")
    survive_full_disk()
    overrides = overrides_from_args(a)
    if a.actors > 0 and not a.serial:
        return run_distributed(a, overrides)
    set_threads(a.threads)
    progress = not a.no_progress
    run_id, run_dir, cfg = _run_folder(a, overrides)
    if cfg is None and (done := _already_complete(run_dir, a.epochs)):
        print(done)
        return 0
    print(f"run folder: {run_dir}")
    viewer, mode, url = start_viewer(a)

    def recorder_for(cfg: Config) -> Recorder:
        return open_recording(run_id, "learner", mode, run_dir, url, send_blueprint=True,
                              attention=attention_paths(cfg))

    if cfg is None:  # --resume
        extra = {"epochs": a.epochs} if a.epochs is not None else None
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
    _keep_serving(viewer, a.serve)
    if rows:
        last = rows[-1]
        in_km = "" if last["val_cost_km"] is None else f" (= {last['val_cost_km']:.0f} km)"
        print(f"done: epoch {last['epoch']}, version {last['version']}, val cost {last['val_cost']:.4f}{in_km}")
    print(f"results in {run_dir} (config.toml, metrics.csv, checkpoints/)")
    print_recording_hint(run_dir, mode)
    return 0


def _run_folder(a: argparse.Namespace, overrides: list[str]) -> tuple[str, Path, Config | None]:
    """(run id, run folder, configuration; None when resuming: the checkpoint's) of a new or resumed
    run; a bad value fails here, before any process starts."""
    if a.resume:
        run_dir = Path(a.resume) if Path(a.resume).is_dir() else Path(a.runs_dir) / a.resume
        keys.check_chunk(run_dir.name, "run id")  # the folder's name is the run id on the wire too
        if not (run_dir / "checkpoints").is_dir():
            raise ConfigError(f"no run to resume at {run_dir}")
        given = [flag for flag, value in (("--preset", a.preset), ("--config", a.config), ("--set", a.overrides),
                                          ("--batches", a.batches), ("--batch-size", a.batch_size),
                                          ("--seed", a.seed)) if value]
        if a.run_id and a.run_id != run_dir.name:
            given.append(f"--run-id {a.run_id} (the run's id is {run_dir.name})")
        if given:
            raise ConfigError(f"--resume continues {run_dir.name} with its saved configuration; only --epochs may "
                              f"change (got {', '.join(given)})")
        return run_dir.name, run_dir, None
    cfg = load_config(a.preset, a.config, overrides)
    resolve_device(cfg.train.device)  # an absent device fails here, before any file or process
    run_id = keys.check_chunk(a.run_id or f"{cfg.preset}-{time.strftime('%Y%m%d-%H%M%S')}", "run id")
    run_dir = Path(a.runs_dir) / run_id
    if (run_dir / "checkpoints").exists():
        raise ConfigError(f"run {run_dir} exists; use --resume {run_id} or another --run-id")
    return run_id, run_dir, cfg


def _already_complete(run_dir: Path, epochs: int | None) -> str | None:
    """What to say when a resumed run has nothing left to do (its epochs, or --epochs, all done).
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


def plan_run(a: argparse.Namespace, overrides: list[str], rerun_args: list[str], run_id: str, run_dir: Path
             ) -> Plan:
    """The learner, the actors and (with --gateway) the QPU gateway of a run, with their arguments
    and a fresh run secret in the learner's environment alone (never on a command line or on disk),
    the gateway its service's secret derived from it (so it can check its clients but speak for no
    actor to the learner), each actor only its own identity keys (so no actor can speak for
    another), and a fresh learner key pair: the private key to the learner alone, the public key
    to every role."""
    runs_dir, logs = run_dir.parent, run_dir / "logs"
    port = a.port or free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    threads = a.threads or max(1, (os.cpu_count() or 1) // (a.actors + 1))
    signer = LearnerSigner.new()
    secret = {SECRET_ENV: new_secret(), PUB_ENV: signer.public_hex}
    run_auth = RunAuth.from_text(secret[SECRET_ENV], "the run secret")

    def own(ident: str) -> dict[str, str]:  # an actor's environment: its own identity key, not the run secret
        return {SECRET_ENV: "", IDENTITY_ENV: run_auth.identity_text(ident), PUB_ENV: signer.public_hex}

    if a.resume:
        config = ["--resume"] + (["--epochs", str(a.epochs)] if a.epochs is not None else [])
    else:
        config = (["--preset", a.preset] if a.preset else []) + (["--config", a.config] if a.config else [])
        config += [x for o in overrides for x in ("--set", o)]
    learner = Child("learner", python_module("learner", "--run-id", run_id, "--runs-dir", str(runs_dir), "--listen",
                                             endpoint, "--threads", str(threads), *config, *rerun_args,
                                             *a.learner_arg), logs / "learner.log",
                    env={**secret, KEY_ENV: signer.private_hex})
    gateway = Child("gateway", python_module("qpu_gateway", "--run-id", run_id, "--connect", endpoint, "--runs-dir",
                                             str(runs_dir), *rerun_args, *a.gateway_arg),
                    logs / "gateway.log", env={**secret, SECRET_ENV: run_auth.service_text(QPU)}) if a.gateway else None
    qpu_args = ["--qpu-gateway", run_id, "--qpu-layout", a.qpu_layout, "--qpu-shots", str(a.qpu_shots)] \
        if a.gateway else []
    actors = [Child(f"a{i}", python_module("actors", "--run-id", run_id, "--actor-id", f"a{i}", "--connect", endpoint,
                                           "--threads", str(threads), "--join-timeout", str(a.startup_timeout),
                                           "--stats", str(run_dir / "actors" / f"a{i}.json"),
                                           "--runs-dir", str(runs_dir), *rerun_args, *qpu_args, *a.actor_arg),
                    logs / f"a{i}.log", env=own(f"a{i}")) for i in range(a.actors)]
    return Plan(run_id, run_dir, port, threads, learner, actors, gateway)


def _start_learner(plan: Plan, timeout: float) -> None:
    plan.learner.start()
    if not wait_port(plan.port, timeout, plan.learner):
        raise RunFailed(f"the learner did not start listening on {plan.endpoint} "
                        f"(exit code {plan.learner.poll()}): {plan.learner.last_line()}")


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
        _wait_role(lambda key=key: key in alive, c, timeout, f"actor {c.name}")


def _stop_roles(plan: Plan) -> None:
    if plan.learner.running:
        log.info("stopping the learner (it writes a final checkpoint)")
        plan.learner.stop(timeout=120.0)
    stop_all([*plan.actors, *([plan.gateway] if plan.gateway is not None else [])], timeout=10.0)


def _keep_serving(viewer: Child | None, serve: bool) -> None:
    if viewer is not None and serve:
        print("the web viewer keeps serving; Ctrl-C to stop it")
        try:
            if viewer.proc is not None:
                viewer.proc.wait()
        except KeyboardInterrupt:
            viewer.stop()


def run_distributed(a: argparse.Namespace, overrides: list[str]) -> int:
    """The learner and `a.actors` actors as child processes on loopback; see the module doc."""
    if a.max_restarts < 0:
        raise ConfigError("--max-restarts must be >= 0")
    run_id, run_dir, cfg = _run_folder(a, overrides)  # bad input fails before the viewer starts
    if cfg is None and (done := _already_complete(run_dir, a.epochs)):
        print(done)
        return 0
    if a.gateway:
        if a.qpu_shots < 1:
            raise ConfigError(f"--qpu-shots must be >= 1, got {a.qpu_shots}")
        if cfg is not None:
            print(gateway_cost(cfg, a.qpu_layout, a.qpu_shots))
    viewer, mode, url = start_viewer(a)
    rerun_args = ["--rerun", mode, "--rerun-actors", ",".join(f"a{i}" for i in range(a.actors))]
    plan = plan_run(a, overrides, rerun_args + (["--rerun-url", url] if url else []), run_id, run_dir)
    stop = threading.Event()
    handler = stopping_handler(stop)
    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    print(f"run folder: {plan.run_dir} (logs in {plan.run_dir / 'logs'})")
    print(f"learner on {plan.endpoint}, {a.actors} actor(s){' + QPU gateway' if a.gateway else ''}, "
          f"{plan.threads} torch thread(s) per process")
    try:
        _start_learner(plan, a.startup_timeout)
        with open_session(connect=[plan.endpoint]) as session:
            alive: set[str] = set()
            sub = session.liveliness().declare_subscriber(
                keys.alive_all(plan.run_id),
                lambda s: (alive.add if s.kind == zenoh.SampleKind.PUT else alive.discard)(str(s.key_expr)),
                history=True)
            _start_roles(plan, alive, a.startup_timeout)
            learner_key = keys.alive(plan.run_id, "learner", "0")
            rc = Watch(plan, a.max_restarts, a.watchdog, stop,
                       lambda: sum(1 for k in list(alive) if "/alive/actor/" in k), lambda: learner_key in alive).run()
            sub.undeclare()
    finally:
        _stop_roles(plan)
        _keep_serving(viewer, a.serve)
        for sig, old in previous.items():
            signal.signal(sig, old)
    print(f"results in {plan.run_dir} (config.toml, metrics.csv, checkpoints/, learner_stats.json, logs/)")
    print_recording_hint(plan.run_dir, mode)
    return rc


def print_recording_hint(run_dir: Path, mode: str) -> None:
    """How to open the run's saved Rerun recording (one file per process, shown as one recording)."""
    if mode == "save" and any(Path(run_dir).glob("recording*.rrd")):
        bin_dir = Path(sys.executable).parent
        with contextlib.suppress(ValueError):
            bin_dir = bin_dir.relative_to(Path.cwd())
        qroute = str(bin_dir / "qroute") if (bin_dir / "qroute").exists() else "qroute"
        print(f"watch it: {qroute} view {run_dir}  (the same as: rerun {run_dir}/recording*.rrd)")


def start_viewer(a: argparse.Namespace) -> tuple[Child | None, str, str | None]:
    """(viewer process or None, rerun mode for the roles, gRPC URL) for the launcher's flags."""
    from supervision.children import Child, wait_port

    if a.no_rerun:
        return None, "none", None
    if a.rerun_connect:
        return None, "connect", a.rerun_connect
    if not (a.viewer or a.serve):
        return None, "save", None
    import rerun_cli

    binary = str(Path(rerun_cli.__file__).parent / "rerun")
    port = free_port()
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    if a.serve:
        argv = [binary, "--serve-web", "--bind", a.rerun_bind, "--port", str(port), "--web-viewer-port",
                str(a.web_port), "--hide-welcome-screen"]
        url = f"rerun+http://{'127.0.0.1' if a.rerun_bind in ('0.0.0.0', '::') else a.rerun_bind}:{port}/proxy"
    else:
        argv = [binary, "--port", str(port), "--hide-welcome-screen", "--expect-data-soon"]
    viewer = Child("viewer", argv, Path(a.runs_dir) / "viewer.log")
    viewer.start()
    if not wait_port(port, 30.0, viewer):
        raise RunFailed(f"the Rerun viewer did not start (see {viewer.log_path}): {viewer.last_line()}")
    if a.serve:
        print(f"web viewer: http://{a.rerun_bind}:{a.web_port}/?url={url}")
    return viewer, "connect", url


def _wait_role(present: object, child: object, timeout: float, what: str) -> None:
    from supervision.children import Child

    assert isinstance(child, Child) and callable(present)
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if present():
            return
        if not child.running:
            raise RunFailed(f"{what} exited with code {child.poll()} before joining: {child.last_line()}")
        time.sleep(0.05)
    raise RunFailed(f"{what} did not appear on Zenoh within {timeout:.0f} s (log: {child.log_path})")


if __name__ == "__main__":
    raise SystemExit(run_main(main))
