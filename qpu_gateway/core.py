"""The gateway's core, without transport: admit jobs, batch them, run them, answer each once.

`Gateway.submit` takes a decoded job with a `respond` callback (the Zenoh server's, or None in
process: then the answer is read from `Pending.reply`) and answers at once what it refuses
(qpu_gateway/admission.py: over budget, busy, replays); the rest wait in a bounded queue.
`process_pending()` runs what is queued now; `serve_forever()` (the worker thread) waits for a
first job, keeps collecting for `window_ms` (up to `max_batch` jobs), answers jobs past their
deadline with a timeout and runs the rest (qpu_gateway/execution.py). The Zenoh shell is
qpu_gateway/service.py.
"""

from __future__ import annotations

import dataclasses
import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from common.rerun_log import Recorder
from common.wire.messages import QpuJob, QpuReply, WireError
from common.wire.protocol import LAYOUTS
from qpu_gateway.admission import MAX_JOB_WORK, Admission
from qpu_gateway.backends import Backend
from qpu_gateway.execution import Executor, ReadoutCorrection
from qpu_gateway.jobs import circuit_count
from qpu_gateway.packing import Packing
from qpu_gateway.topology import Chip, chip_coords

log = logging.getLogger(__name__)

RATE_WINDOW_S = 1.0  # the live view's gateway rates: per second over at least this long


@dataclass
class Pending:
    job: QpuJob
    respond: Callable[[QpuReply], None] | None  # how the answer reaches the asker (None: read `reply`)
    received: float
    reply: QpuReply | None = None  # set when answered (the in-process path reads it)
    work: int = 0  # `job_work`, counted against the budgets until answered


@dataclass
class GatewayOptions:
    """How the gateway batches and what it admits (qpu_gateway/admission.py for the budgets)."""

    window_ms: float = 5.0  # how long a batch keeps collecting after its first job
    max_batch: int = 64  # jobs per batch at most
    max_queue: int = 256  # jobs waiting at most (more: "busy")
    rounds: int = 1  # rounds of the placements per call, separated by an active RESET
    max_job_work: int = MAX_JOB_WORK
    max_pending_work: int | None = None  # None: 4 x max_job_work
    client_share: float = 0.5  # of max_pending_work, per client
    objective: str = "count"  # packing by count, fidelity or threshold
    threshold: float = 0.0


@dataclass
class GatewayCounters:
    jobs: int = 0
    answered: int = 0
    errors: int = 0
    busy: int = 0
    over_budget: int = 0
    replays: int = 0
    unauthenticated: int = 0
    timeouts: int = 0
    calls: int = 0
    circuits: int = 0
    shots: int = 0
    slots_used: int = 0
    slots_offered: int = 0
    batches: int = 0
    queue_depth: int = 0
    busy_s: float = 0.0
    started: float = field(default_factory=time.monotonic)

    def to_dict(self) -> dict[str, Any]:
        d = {k: v for k, v in self.__dict__.items() if k != "started"}
        up = time.monotonic() - self.started
        d["uptime_s"] = up
        d["utilisation"] = self.slots_used / self.slots_offered if self.slots_offered else 0.0
        d["busy_share"] = self.busy_s / up if up > 0 else 0.0
        return d


class Gateway:
    """Admission, the queue and its batches, execution and the counters of one gateway."""

    def __init__(self, chip: Chip, backend: Backend, options: GatewayOptions | None = None,
                 correction: ReadoutCorrection | None = None, recorder: Recorder | None = None) -> None:
        o = options or GatewayOptions()
        self.options = o
        self.chip = chip
        self.backend = backend
        backend.chip = chip  # the chip whose calls the backend runs (qpu_gateway/backends.py)
        self.admission = Admission(o.max_job_work, o.max_pending_work, o.client_share)
        self.executor = Executor(chip, backend, o.rounds, correction, o.objective, o.threshold)
        self.counters = GatewayCounters()
        self._queue: queue.Queue[Pending] = queue.Queue(maxsize=o.max_queue)
        self._lock = threading.Lock()
        self.stop = threading.Event()
        self.recorder = recorder or Recorder(None, "gateway")
        self._rated: tuple[float, dict[str, Any]] = (time.monotonic(), {})  # the last rates' time and counters

    @property
    def queued(self) -> int:
        """Jobs waiting for a batch."""
        return self._queue.qsize()

    def packing(self, layout: str) -> Packing:
        return self.executor.packing(layout)

    def note(self, counter: str) -> None:
        """Count one event the transport saw (`jobs`, `unauthenticated`, `errors`)."""
        with self._lock:
            setattr(self.counters, counter, getattr(self.counters, counter) + 1)

    def validate(self, job: QpuJob) -> None:
        """WireError when this gateway cannot run `job` at all."""
        if job.shots == 0 and self.backend.runs_circuits:
            raise WireError(f"shots 0 asks for exact values; this gateway runs the {self.backend.name} backend")
        if self.backend.runs_circuits and self.packing(job.layout).count == 0:
            raise WireError(f"layout {job.layout} has no placement on {self.chip.name}")

    # ------------------------------------------------------------------ intake
    def submit(self, job: QpuJob, respond: Callable[[QpuReply], None] | None = None) -> Pending:
        """Queue a decoded job, or answer it at once: over budget (error), busy (retry later), a replay."""
        p = Pending(job, respond, time.monotonic())
        with self._lock:
            work, refusal, counter = self.admission.admit(job, circuit_count(job), time.time())
            if counter is not None:
                setattr(self.counters, counter, getattr(self.counters, counter) + 1)
            if refusal is None:
                p.work = work
        if refusal is not None:
            self._reply(p, QpuReply(job.job_id, False, refusal, backend=self.backend.name))
            return p
        try:
            self._queue.put_nowait(p)
        except queue.Full:
            with self._lock:
                self.counters.busy += 1
            self._reply(p, QpuReply(job.job_id, False, "busy: the gateway's queue is full, retry later",
                                    backend=self.backend.name))
        with self._lock:
            self.counters.queue_depth = self._queue.qsize()
        return p

    def _reply(self, p: Pending, reply: QpuReply) -> None:
        """Answer `p` once: its work off the budgets, then its `respond` (a failure is logged)."""
        if p.reply is not None:
            return  # each job is answered once
        p.reply = reply
        with self._lock:
            if p.work:
                self.admission.release(p.job.client, p.work)
                p.work = 0
        if p.respond is not None:
            try:
                p.respond(reply)
            except Exception as exc:  # the asker may be gone; the gateway goes on
                log.warning("reply to %s not sent: %s", reply.job_id, exc)

    def _expired(self, p: Pending, now: float) -> bool:
        """Answer `p` with a timeout if its deadline has passed; whether it had (or was answered)."""
        if p.reply is not None:
            return True
        if now - p.received <= p.job.deadline_ms / 1000.0:
            return False
        with self._lock:
            self.counters.timeouts += 1
        self._reply(p, QpuReply(p.job.job_id, False, f"timeout: deadline of {p.job.deadline_ms:.0f} ms "
                                "passed before the job could finish", backend=self.backend.name))
        return True

    # ------------------------------------------------------------------ batches
    def process_pending(self) -> int:
        """Run every job queued now as one batch (no waiting); how many there were."""
        batch: list[Pending] = []
        while True:
            try:
                batch.append(self._queue.get_nowait())
            except queue.Empty:
                break
        if batch:
            self._run_batch(batch)
        return len(batch)

    def serve_forever(self) -> None:
        """The worker: batches of the queue's jobs, `window_ms` after each first one, until `stop`."""
        while not self.stop.is_set():
            try:
                first = self._queue.get(timeout=0.1)
            except queue.Empty:
                continue
            batch = [first]
            end = time.monotonic() + self.options.window_ms / 1000.0
            while len(batch) < self.options.max_batch:
                left = end - time.monotonic()
                if left <= 0:
                    break
                try:
                    batch.append(self._queue.get(timeout=left))
                except queue.Empty:
                    break
            self._run_batch(batch)

    def _run_batch(self, batch: list[Pending]) -> None:
        with self._lock:
            self.counters.queue_depth = self._queue.qsize()
        t0 = time.monotonic()
        try:
            self.process(batch)
        except Exception as exc:  # never let one batch take the service down
            log.exception("batch failed")
            for p in batch:
                self._reply(p, QpuReply(p.job.job_id, False, f"internal error: {exc}", backend=self.backend.name))
        with self._lock:
            self.counters.busy_s += time.monotonic() - t0
        self._log_stats(1e3 * (time.monotonic() - min(p.received for p in batch)))

    def process(self, batch: list[Pending]) -> None:
        """Run `batch` now: jobs past their deadline answered with a timeout, the rest with values."""
        now = time.monotonic()
        live = [p for p in batch if not self._expired(p, now)]
        answers, tally = self.executor.run(live, self._expired, time.monotonic)
        with self._lock:
            for f in dataclasses.fields(tally):  # the tally's counters are the gateway's of the same names
                setattr(self.counters, f.name, getattr(self.counters, f.name) + getattr(tally, f.name))
        for a in answers:
            a.stats["wall_ms"] = 1e3 * (time.monotonic() - a.pending.received)
            with self._lock:
                self.counters.answered += 1
            self._reply(a.pending, QpuReply(a.pending.job.job_id, True, "", a.values, a.stderr,
                                            self.backend.describe(), a.stats))

    # ------------------------------------------------------------------ what it shows
    def stats(self) -> dict[str, Any]:
        """The counters, the backend, the chip, the packings and the clients' admitted work."""
        with self._lock:
            return {**self.counters.to_dict(), "backend": self.backend.describe(), "chip": self.chip.describe(),
                    "packings": {k: v.describe() for k, v in self.executor.packings.items()},
                    "pending_work": self.admission.pending_work, "clients": dict(self.admission.client_work)}

    def log_chip(self) -> None:
        """Rerun: the chip's qubits and couplers with the placements of every layout."""
        if not self.recorder.enabled:
            return
        placements = {lay: self.packing(lay).placements for lay in LAYOUTS}
        for lay, plcs in placements.items():
            self.executor.placement_circuits.setdefault(lay, {p: 0 for p in plcs})
        self.recorder.chip(sorted(self.chip.qubits), self.chip.edges, chip_coords(self.chip), placements)

    def _log_stats(self, latency_ms: float) -> None:
        """Rerun, after each batch: its latency, the queue and the utilisation; at most once per
        `RATE_WINDOW_S`, the rates since the last time (calls, busy replies, timeouts, circuits,
        shots per second) and the placements coloured by the circuits each has run."""
        if not self.recorder.enabled:
            return
        c = self.counters.to_dict()
        values = {"latency_ms": latency_ms, "queue_depth": c["queue_depth"], "utilisation": c["utilisation"]}
        now = time.monotonic()
        then, before = self._rated
        if now - then >= RATE_WINDOW_S:
            for name in ("calls", "busy", "timeouts", "circuits", "shots"):
                values[f"{name}_per_s"] = (c[name] - before.get(name, 0)) / (now - then)
            self._rated = (now, c)
            use = {lay: list(n.items()) for lay, n in self.executor.placement_circuits.items()}
            self.recorder.placement_use(use)
        self.recorder.gateway_stats(values)
