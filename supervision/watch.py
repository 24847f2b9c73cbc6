"""The distributed run's watch loop: epochs printed as they land, children restarted with backoff, a
watchdog when no actor is alive; the learner's progress as lines; the run as data (`Plan`)."""

from __future__ import annotations

import csv
import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.errors import QrouteError
from learner.checkpoint import checkpoint_files
from supervision.children import Child

log = logging.getLogger(__name__)


class RunFailed(QrouteError):
    """A role of a distributed run died or never appeared."""


@dataclass
class Plan:
    """A distributed run as data: which children, with which arguments, where (one function builds
    it, `plan_run`; `Watch` supervises it)."""

    run_id: str
    run_dir: Path
    port: int
    threads: int
    learner: Child
    actors: list[Child]
    gateway: Child | None = None
    router: Child | None = None  # with one, every role joins it in client mode on `endpoint`

    @property
    def services(self) -> list[Child]:
        """The children beside the learner and the actors: the gateway, the router."""
        return [c for c in (self.gateway, self.router) if c is not None]

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"


class Watch:
    """The supervision loop of a distributed run: epochs printed as they land, the learner's exit
    ends the run, actors and the gateway restarted with backoff when they exit while the learner
    lives (failed exits bounded by `max_restarts`), and a watchdog that ends the run with an error
    when no actor has been alive for `watchdog` seconds."""

    def __init__(self, plan: Plan, max_restarts: int, watchdog: float, stop: threading.Event,
                 actors_alive: Callable[[], int], learner_alive: Callable[[], bool]) -> None:
        """`actors_alive`: how many actors' liveliness tokens are seen; `learner_alive`: whether the learner's is."""
        self.learner, self.actors, self.services = plan.learner, plan.actors, plan.services
        self.max_restarts, self.watchdog, self.stop = max_restarts, watchdog, stop
        self.run_dir, self.actors_alive, self.learner_alive = plan.run_dir, actors_alive, learner_alive
        self.printed = 0
        self.last_actor = time.monotonic()
        self.progress = ProgressPrinter(plan.run_dir / "progress.json")

    def run(self) -> int:
        while True:
            self.printed = _print_epochs(self.run_dir / "metrics.csv", self.printed)
            self.progress.poll()
            if self.stop.is_set():
                log.info("interrupted: stopping the run")
                self.learner.stop(timeout=120.0)
                _print_epochs(self.run_dir / "metrics.csv", self.printed)
                return 0
            rc = self.learner.poll()
            if rc is not None:
                _print_epochs(self.run_dir / "metrics.csv", self.printed)
                if rc == 0:
                    return 0
                raise RunFailed(f"the learner died (exit code {rc}); {_resume_hint(self.run_dir)} "
                                f"Last log line: {self.learner.last_line()}")
            for c in [*self.actors, *self.services]:
                self._tend(c)
            if self.actors and all(c.gave_up for c in self.actors):
                self.learner.stop(timeout=120.0)
                raise RunFailed("every actor failed repeatedly; the learner was stopped (see the actors' logs)")
            self._watchdog()
            time.sleep(0.2)

    def _tend(self, c: Child) -> None:
        code = c.exited()
        if code is not None and not c.gave_up:
            if c.failures > self.max_restarts:
                log.error("%s exited with code %s %d times in a row: giving up on it", c.name, code, c.failures)
                c.gave_up = True
            else:
                delay = c.schedule_restart()
                if code or self.learner_alive():  # a clean stop because the learner is finishing is no news
                    (log.warning if code else log.info)("%s exited with code %s%s; a restart is due in %.0f s",
                                                        c.name, code, f" (failure {c.failures}/{self.max_restarts})"
                                                        if c.failures else "", delay)
        if c.due() and self.learner_alive():  # a learner that is finishing gets no new actors
            log.warning("%s exited while the learner runs: restarting it (start %d)", c.name, c.starts + 1)
            c.start()

    def _watchdog(self) -> None:
        now = time.monotonic()
        if self.actors_alive() > 0:
            self.last_actor = now
        elif now - self.last_actor > self.watchdog:
            self.learner.stop(timeout=120.0)
            raise RunFailed(f"no actor has been alive for {self.watchdog:.0f} s; the learner was stopped "
                            f"({_resume_hint(self.run_dir)})")


def _resume_hint(run_dir: Path) -> str:
    """Where to continue from, naming a checkpoint only if one exists."""
    ckpts = checkpoint_files(run_dir / "checkpoints")
    if not ckpts:
        return "no checkpoint was written yet: start the run again."
    return f"its newest checkpoint is {ckpts[-1]}: continue with --resume {run_dir.name}."


class ProgressPrinter:
    """The learner's progress.json (learner.trainer.Heartbeat) as a line every `every` seconds and
    at each phase change: the epoch's batches, the rate and the time left, or the epoch end."""

    def __init__(self, path: Path, every: float = 10.0) -> None:
        self.path, self.every = path, every
        self._last = 0.0
        self._seen: tuple[Any, ...] = ()

    def poll(self) -> str | None:
        now = time.monotonic()
        try:
            p = json.loads(self.path.read_text())
            key = (p["phase"], int(p["epoch"]))
        except (OSError, ValueError, KeyError, TypeError):
            return None
        if key == self._seen[:2] and now - self._last < self.every:
            return None
        if key + (p.get("batches_done"),) == self._seen:
            return None  # nothing new since the last line
        try:
            line = progress_line(p)
        except (KeyError, TypeError, ValueError):  # a file from another version: no line, no crash
            return None
        self._last, self._seen = now, key + (p.get("batches_done"),)
        print(line, flush=True)
        return line


def progress_line(p: dict[str, Any]) -> str:
    def secs(x: Any) -> str:
        return f"{float(x):.0f} s" if isinstance(x, (int, float)) else "?"

    if p["phase"] == "epoch end":
        last = p.get("epoch_end_s")
        return (f"epoch {p['epoch']}: epoch end (baseline test, validation, checkpoint)"
                + (f", about {secs(last)} (the last one's time)" if last is not None else ""))
    rate = p.get("instances_per_s")
    return (f"epoch {p['epoch']}: {p['batches_done']}/{p['batches']} batches"
            + (f", {float(rate):.0f} inst/s" if isinstance(rate, (int, float)) else "")
            + f", about {secs(p.get('epoch_left_s'))} left in the epoch")


def _print_epochs(path: Path, printed: int) -> int:
    if not path.exists():
        return printed
    with path.open() as f:
        rows = list(csv.DictReader(f))
    for r in rows[printed:]:
        in_km = f" (= {float(r['val_cost_km']):.0f} km)" if r.get("val_cost_km") else ""
        print(f"epoch {r['epoch']}: version {r['version']}, cost {float(r['cost']):.4f}, "
              f"val cost {float(r['val_cost']):.4f}{in_km}, {float(r['instances_per_s']):.0f} inst/s, "
              f"dropped {r.get('dropped_batches', 0)}", flush=True)
    return max(printed, len(rows))
