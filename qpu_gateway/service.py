"""The gateway service: collect jobs from all actors in a short window, pack, run, reply.

A Zenoh queryable on `qroute/<run>/qpu/jobs` takes :class:`QpuJob` payloads. The callback only
decodes and queues (a malformed job gets an error reply at once; a full queue a "busy" reply);
a worker thread waits for the first job, keeps collecting for `window_ms` (up to `max_batch`
jobs), answers jobs past their deadline with a timeout error, expands the rest into circuits,
packs the circuits of all jobs of one layout into shared calls (placements x rounds), runs the
calls on the backend, and replies to each job once with its values, standard errors and the
statistics of the calls that served it. Counters answer queries on `qroute/<run>/qpu/stats`.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import zenoh

from common.quantum.circuits import Distribution
from common.rerun_log import Recorder
from common.wire import keys
from common.wire.messages import QpuJob, QpuReply, WireError
from qpu_gateway.backends import Backend, Call, build_call
from qpu_gateway.jobs import Task, estimate, exact_values, expand, settings_per_circuit
from qpu_gateway.packing import Packing, pack
from qpu_gateway.topology import Chip, chip_coords

log = logging.getLogger(__name__)


@dataclass
class Pending:
    job: QpuJob
    query: zenoh.Query | None
    received: float
    reply: QpuReply | None = None  # set when answered (the in-process path reads it)


@dataclass
class Counters:
    jobs: int = 0
    answered: int = 0
    errors: int = 0
    busy: int = 0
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


class ReadoutCorrection:
    """Per-qubit symmetric flip rates eps_q: parity means are divided by prod(1 - 2 eps_q)."""

    def __init__(self, eps: dict[int, float]) -> None:
        self.eps = eps

    def apply(self, d: Distribution, placement: tuple[int, ...]) -> Distribution:
        scale = np.array([1 - 2 * self.eps.get(q, 0.0) for q in placement])
        return _Mitigated(d.bits, d.weights, d.shots, scale)


class _Mitigated(Distribution):
    def __init__(self, bits: np.ndarray, weights: np.ndarray, shots: int | None, scale: np.ndarray) -> None:
        super().__init__(bits, weights, shots)
        self.scale = scale

    def parity_mean(self, cols: list[int]) -> tuple[float, float]:
        m, se = super().parity_mean(cols)
        f = float(np.prod(self.scale[cols])) if cols else 1.0
        return m / f, se / f


class Gateway:
    def __init__(self, chip: Chip, backend: Backend, window_ms: float = 5.0, max_batch: int = 64,
                 max_queue: int = 256, rounds: int = 1, correction: ReadoutCorrection | None = None) -> None:
        self.chip = chip
        self.backend = backend
        self.window = window_ms / 1000.0
        self.max_batch = max_batch
        self.rounds = max(1, rounds)
        self.correction = correction
        self.packings: dict[str, Packing] = {}
        self.counters = Counters()
        self._queue: queue.Queue[Pending] = queue.Queue(maxsize=max_queue)
        self._lock = threading.Lock()
        self.stop = threading.Event()
        self.recorder = Recorder(None, "gateway")

    def log_chip(self) -> None:
        """Rerun: the chip's qubits and couplers with the placements of every layout."""
        if not self.recorder.enabled:
            return
        placements = {lay: self.packing(lay).placements for lay in ("line6", "4q", "factorized")}
        self.recorder.chip(sorted(self.chip.qubits), self.chip.edges, chip_coords(self.chip), placements)

    def _log_stats(self, latency_ms: float) -> None:
        c = self.counters.to_dict()
        self.recorder.scalars("qpu/stats", {"queue_depth": c["queue_depth"], "utilisation": c["utilisation"],
                                            "calls": c["calls"], "shots": c["shots"], "circuits": c["circuits"],
                                            "latency_ms": latency_ms, "busy_replies": c["busy"],
                                            "timeouts": c["timeouts"]}, None)

    def packing(self, layout: str) -> Packing:
        if layout not in self.packings:
            self.packings[layout] = pack(self.chip, layout)
            log.info("%s", self.packings[layout].describe())
        return self.packings[layout]

    # ------------------------------------------------------------------ intake (zenoh thread)
    def _reply(self, query: zenoh.Query | None, key: str, reply: QpuReply, pending: Pending | None = None) -> None:
        if pending is not None:
            pending.reply = reply
        if query is not None:
            try:
                query.reply(key, reply.encode())
            finally:
                query.drop()

    def on_query(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        payload = query.payload.to_bytes() if query.payload is not None else b""
        with self._lock:
            self.counters.jobs += 1
        try:
            job = QpuJob.decode(payload)
            self._validate(job)
        except WireError as exc:
            with self._lock:
                self.counters.errors += 1
            self._reply(query, key, QpuReply(_job_id(payload), False, f"bad job: {exc}", backend=self.backend.name))
            return
        self.submit(job, query, key)

    def submit(self, job: QpuJob, query: zenoh.Query | None = None, key: str = "") -> Pending:
        p = Pending(job, query, time.monotonic())
        try:
            self._queue.put_nowait(p)
        except queue.Full:
            with self._lock:
                self.counters.busy += 1
            self._reply(query, key, QpuReply(job.job_id, False, "busy: the gateway's queue is full, retry later",
                                             backend=self.backend.name), p)
        with self._lock:
            self.counters.queue_depth = self._queue.qsize()
        return p

    def _validate(self, job: QpuJob) -> None:
        if job.shots == 0 and self.backend.runs_circuits:
            raise WireError(f"shots 0 asks for exact values; this gateway runs the {self.backend.name} backend")
        if self.backend.runs_circuits and self.packing(job.layout).count == 0:
            raise WireError(f"layout {job.layout} has no placement on {self.chip.name}")

    # ------------------------------------------------------------------ worker
    def serve_forever(self) -> None:
        while not self.stop.is_set():
            try:
                first = self._queue.get(timeout=0.1)
            except queue.Empty:
                continue
            batch = [first]
            end = time.monotonic() + self.window
            while len(batch) < self.max_batch:
                left = end - time.monotonic()
                if left <= 0:
                    break
                try:
                    batch.append(self._queue.get(timeout=left))
                except queue.Empty:
                    break
            with self._lock:
                self.counters.queue_depth = self._queue.qsize()
            t0 = time.monotonic()
            try:
                self.process(batch)
            except Exception as exc:  # never let one batch take the service down
                log.exception("batch failed")
                for p in batch:
                    if p.reply is None:
                        self._reply(p.query, _key(p), QpuReply(p.job.job_id, False, f"internal error: {exc}",
                                                               backend=self.backend.name), p)
            with self._lock:
                self.counters.busy_s += time.monotonic() - t0
            self._log_stats(1e3 * (time.monotonic() - min(p.received for p in batch)))

    def process(self, batch: list[Pending]) -> None:
        now = time.monotonic()
        live = []
        for p in batch:
            if now - p.received > p.job.deadline_ms / 1000.0:
                with self._lock:
                    self.counters.timeouts += 1
                self._reply(p.query, _key(p), QpuReply(p.job.job_id, False,
                                                       f"timeout: deadline of {p.job.deadline_ms:.0f} ms passed "
                                                       "before the job could run", backend=self.backend.name), p)
            else:
                live.append(p)
        if not self.backend.runs_circuits:
            for p in live:
                v = exact_values(p.job)
                stats = {"circuits": 0, "calls": 0, "shots": 0, "layout": p.job.layout,
                         "settings": settings_per_circuit(p.job.layout, p.job.orientation)}
                self._answer(p, v, torch.zeros_like(v), stats)
            return
        by_layout: dict[str, list[Pending]] = {}
        for p in live:
            by_layout.setdefault(p.job.layout, []).append(p)
        for layout, group in by_layout.items():
            self._run_layout(layout, group)

    def _run_layout(self, layout: str, group: list[Pending]) -> None:
        pk = self.packing(layout)
        tasks: list[Task] = []
        for idx, p in enumerate(group):
            tasks.extend(expand(idx, p.job))
        shots = max(p.job.shots for p in group)  # one call has one shot count; jobs get at least theirs
        per_call = pk.count * self.rounds
        dists: list[Distribution] = []
        calls_of: dict[int, set[int]] = {i: set() for i in range(len(group))}
        n_calls = 0
        for start in range(0, len(tasks), per_call):
            chunk = tasks[start:start + per_call]
            call: Call = build_call(layout, [t.program for t in chunk], pk.placements, self.chip)
            out = self.backend.run(call, shots)
            if self.correction is not None:
                out = [self.correction.apply(d, s.placement) for d, s in zip(out, call.slots)]
            dists.extend(out)
            for t in chunk:
                calls_of[t.job].add(n_calls)
            n_calls += 1
            with self._lock:
                self.counters.calls += 1
                self.counters.circuits += len(chunk)
                self.counters.shots += shots
                self.counters.slots_used += len(chunk)
                self.counters.slots_offered += per_call
        by_job: dict[int, tuple[list[Task], list[Distribution]]] = {i: ([], []) for i in range(len(group))}
        for t, d in zip(tasks, dists):
            by_job[t.job][0].append(t)
            by_job[t.job][1].append(d)
        for i, p in enumerate(group):
            ts, ds = by_job[i]
            v, se = estimate(p.job, ts, ds)
            shared = sum(1 for c in calls_of[i] if any(c in calls_of[o] for o in calls_of if o != i))
            stats = {"layout": layout, "circuits": len(ts), "calls": len(calls_of[i]), "shared_calls": shared,
                     "batch_jobs": len(group), "batch_calls": n_calls, "shots": shots,
                     "settings": settings_per_circuit(layout, p.job.orientation),
                     "placements_per_call": pk.count, "rounds": self.rounds,
                     "utilisation": len(tasks) / (n_calls * per_call) if n_calls else 0.0,
                     "chip": self.chip.name, "mitigated": self.correction is not None}
            self._answer(p, v, se, stats)

    def _answer(self, p: Pending, values: torch.Tensor, stderr: torch.Tensor, stats: dict[str, Any]) -> None:
        stats["wall_ms"] = 1e3 * (time.monotonic() - p.received)
        with self._lock:
            self.counters.answered += 1
        self._reply(p.query, _key(p), QpuReply(p.job.job_id, True, "", values, stderr, self.backend.describe(), stats),
                    p)

    # ------------------------------------------------------------------ zenoh
    def serve(self, session: zenoh.Session, run_id: str) -> None:
        """Declare the queryables and a liveliness token; run the worker until `stop` is set."""
        token = session.liveliness().declare_token(keys.alive(run_id, "gateway", "0"))
        q_jobs = session.declare_queryable(keys.qpu_jobs(run_id), self.on_query)
        q_stats = session.declare_queryable(keys.qpu_stats(run_id), self._on_stats)
        last_log = time.monotonic()
        worker = threading.Thread(target=self.serve_forever, name="gateway-worker", daemon=True)
        worker.start()
        try:
            while not self.stop.is_set():
                time.sleep(0.2)
                if time.monotonic() - last_log > 30:
                    last_log = time.monotonic()
                    c = self.counters.to_dict()
                    log.info("queue %d, %d jobs answered, %d calls, %d circuits, %d shots, utilisation %.0f%%",
                             c["queue_depth"], c["answered"], c["calls"], c["circuits"], c["shots"],
                             100 * c["utilisation"])
        finally:
            self.stop.set()
            worker.join(timeout=10)
            q_jobs.undeclare()
            q_stats.undeclare()
            token.undeclare()

    def _on_stats(self, query: zenoh.Query) -> None:
        with self._lock:
            data = {**self.counters.to_dict(), "backend": self.backend.describe(), "chip": self.chip.describe(),
                    "packings": {k: v.describe() for k, v in self.packings.items()}}
        query.reply(str(query.key_expr), json.dumps(data))


def _key(p: Pending) -> str:
    return str(p.query.key_expr) if p.query is not None else ""


def _job_id(payload: bytes) -> str:
    """The job id of a payload that failed to decode, when it can still be read."""
    try:
        import msgpack

        obj = msgpack.unpackb(payload, raw=False)
        if isinstance(obj, dict) and isinstance(obj.get("job_id"), str):
            return obj["job_id"][:128]
    except Exception:
        pass
    return ""
