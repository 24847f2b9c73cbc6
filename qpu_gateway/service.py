"""The gateway service: collect jobs from all actors in a short window, pack, run, reply.

A Zenoh queryable on `qroute/<run>/qpu/jobs` takes :class:`QpuJob` payloads. The callback only
decodes and queues (a malformed job gets an error reply at once; a full queue a "busy" reply);
a worker thread waits for the first job, keeps collecting for `window_ms` (up to `max_batch`
jobs), answers jobs past their deadline with a timeout error, expands the rest into circuits,
packs the circuits of all jobs of one layout into shared calls (placements x rounds), runs the
calls on the backend, and replies to each job once with its values, standard errors and the
statistics of the calls that served it. GatewayCounters answer queries on `qroute/<run>/qpu/stats`.

Budgets (the gateway is shared; one client must not hold it for long):
- a job's work is priced per circuit and per shot, circuits x (CIRCUIT_SHOTS + shots) in
  shot-equivalents, so that shots = 1 is not nearly free (the sampled backend's time is all per
  circuit, benchmarks/gateway_pricing.py; a QPU's grows with the shots too); a job above
  `max_job_work` gets an error reply ("over budget") at once, before any circuit is built;
- queued and running work is capped at `max_pending_work` in all ("busy") and at `client_share`
  of that per client id ("busy" for that client only), so one client cannot starve the others;
- deadlines are checked before every call, not only when a batch starts: a job whose deadline
  passes while its batch runs gets its "timeout" reply at once and its remaining circuits are
  dropped from the later calls; a simulating backend runs a batch in chunks of at most
  CHUNK_CIRCUITS circuits with the deadlines checked between them (and its memory bounded by a
  chunk, the results by `max_pending_work`: at most 4 of the largest legal jobs at once);
- a job asked again gets a "replay" error, so a peer that captured a sealed job cannot spend its
  owner's share with it: a job states when it was sent (`sent_at`, the client's clock, under its
  seal), one sent more than its deadline plus CLOCK_SKEW_S ago (or CLOCK_SKEW_S ahead) is refused
  as "stale", and each client's job ids are remembered until that span has passed, so no replay
  outlives the memory; a client with REMEMBERED_PER_CLIENT jobs in its span gets "busy" (clients
  on two hosts need clocks within CLOCK_SKEW_S, e.g. NTP).
With a secret (common/wire/auth.py: the gateway holds its service's secret, derived from the run
secret, not the run secret itself) a job must be sealed with the key of the client it names (its
identity key for the gateway, derived from that secret), so the per-client share is bound to who
sealed the job; replies are sealed with the same key.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np
import torch
import zenoh

from common.errors import ConfigError
from common.quantum.circuits import Distribution
from common.rerun_log import Recorder
from common.wire import keys
from common.wire.auth import RunAuth
from common.wire.messages import QpuJob, QpuReply, WireError
from common.wire.protocol import LAYOUTS
from qpu_gateway.backends import Backend, Call, build_call
from qpu_gateway.jobs import Task, circuit_count, estimate, exact_values, expand, settings_per_circuit
from qpu_gateway.packing import Packing, pack, pack_scored
from qpu_gateway.topology import Chip, chip_coords

log = logging.getLogger(__name__)

CIRCUIT_SHOTS = 1000
"""What one circuit is priced at, in shots. Measured (benchmarks/gateway_pricing.py, an EPYC): the
sampled backend spends ~200 us per circuit of a paper-sized job whatever its shots (1 to 10^6: it
draws the counts of a circuit's outcomes at once); on a QPU every shot is one more run of the
program. 1,000 makes the circuits the larger part of a job's price without making shots free."""
# A paper-sized job (4 heads, 21 nodes, line6, 2 settings, 500 shots: 3,528 circuits) is 5.3e6
# shot-equivalents; 6e7 is about 11 paper jobs, a few minutes of the worker at most.
MAX_JOB_WORK = 60_000_000
CHUNK_CIRCUITS = 8192  # circuits a simulating backend runs at once (~25 MB), deadlines checked between chunks
RATE_WINDOW_S = 1.0  # the live view's gateway rates: per second over at least this long
REMEMBERED_PER_CLIENT = 65536  # job ids a client may have in its replay span at once (more: "busy")
MAX_CLIENTS = 4096  # client ids with jobs in their replay span at once (without a secret ids are free)
CLOCK_SKEW_S = 30.0  # how far a client's clock may be from the gateway's


@dataclass
class Pending:
    job: QpuJob
    query: zenoh.Query | None
    received: float
    reply: QpuReply | None = None  # set when answered (the in-process path reads it)
    work: int = 0  # `job_work`, counted against the budgets until answered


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

    def parity_means(self, col_sets: tuple[tuple[int, ...], ...]) -> tuple[np.ndarray, np.ndarray]:
        m, se = super().parity_means(col_sets)
        f = np.array([float(np.prod(self.scale[list(c)])) if c else 1.0 for c in col_sets])
        return m / f, se / f


class Gateway:
    def __init__(self, chip: Chip, backend: Backend, window_ms: float = 5.0, max_batch: int = 64,
                 max_queue: int = 256, rounds: int = 1, correction: ReadoutCorrection | None = None,
                 max_job_work: int = MAX_JOB_WORK, max_pending_work: int | None = None, client_share: float = 0.5,
                 auth: RunAuth | None = None, recorder: Recorder | None = None, objective: str = "count",
                 threshold: float = 0.0) -> None:
        self.chip = chip
        self.objective = objective  # packing by count, fidelity or threshold (qpu_gateway/packing.py)
        self.threshold = threshold
        backend.chip = chip
        self.max_job_work = max_job_work
        self.max_pending_work = max_pending_work if max_pending_work is not None else 4 * max_job_work
        self.client_share = client_share
        self.auth = auth or RunAuth(None)
        self.pending_work = 0
        self.client_work: dict[str, int] = {}
        self._asked: dict[str, dict[str, float]] = {}  # per client: job id -> when a replay of it turns stale
        self.backend = backend
        self.window = window_ms / 1000.0
        self.max_batch = max_batch
        self.rounds = max(1, rounds)
        self.correction = correction
        self.packings: dict[str, Packing] = {}
        self._best: dict[tuple[str, int], list[tuple[int, ...]]] = {}  # the best k placements per layout
        self.counters = GatewayCounters()
        self._queue: queue.Queue[Pending] = queue.Queue(maxsize=max_queue)
        self._lock = threading.Lock()
        self.stop = threading.Event()
        self.recorder = recorder or Recorder(None, "gateway")
        self._rated: tuple[float, dict[str, Any]] = (time.monotonic(), {})  # the last rates' time and counters
        self.placement_circuits: dict[str, dict[tuple[int, ...], int]] = {}  # circuits run per placement

    def log_chip(self) -> None:
        """Rerun: the chip's qubits and couplers with the placements of every layout."""
        if not self.recorder.enabled:
            return
        placements = {lay: self.packing(lay).placements for lay in LAYOUTS}
        with self._lock:
            for lay, plcs in placements.items():
                self.placement_circuits.setdefault(lay, {p: 0 for p in plcs})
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
            for name, counter in (("calls", "calls"), ("busy", "busy"), ("timeouts", "timeouts"),
                                  ("circuits", "circuits"), ("shots", "shots")):
                values[f"{name}_per_s"] = (c[counter] - before.get(counter, 0)) / (now - then)
            self._rated = (now, c)
            with self._lock:
                use = {lay: list(n.items()) for lay, n in self.placement_circuits.items()}
            self.recorder.placement_use(use)
        self.recorder.gateway_stats(values)

    def packing(self, layout: str) -> Packing:
        if layout not in self.packings:
            if self.objective == "count":
                self.packings[layout] = pack(self.chip, layout)
            else:
                self.packings[layout] = pack_scored(self.chip, layout, self.objective, self.threshold)
            if not self.packings[layout].count:
                log.warning("no %s placement on %s%s", layout, self.chip.name,
                            " above the threshold" if self.objective == "threshold" else "")
            log.info("%s", self.packings[layout].describe())
        return self.packings[layout]

    def placements_for(self, layout: str, k: int) -> list[tuple[int, ...]]:
        """The placements of a call of `k` circuits: the packing's; when k is less than its count
        and the packing goes by fidelity, the best k disjoint placements (exact, cached per k)."""
        pk = self.packing(layout)
        if self.objective == "count" or k >= pk.count or not self.chip.calibrated:
            return pk.placements
        if (layout, k) not in self._best:
            try:
                best = pack_scored(self.chip, layout, self.objective, self.threshold, count=k).placements
            except ConfigError as exc:  # the search's budget ran out before K: the packing's own serve
                log.warning("best %d %s placements not found (%s); using the packing's", k, layout, exc)
                best = pk.placements
            self._best[layout, k] = best
        return self._best[layout, k]

    # ------------------------------------------------------------------ intake (zenoh thread)
    def _reply(self, query: zenoh.Query | None, key: str, reply: QpuReply, pending: Pending | None = None,
               client: str | None = None) -> None:
        """Answer once, sealed with the asking client's key (its own, derived from the run secret)."""
        if pending is not None:
            if pending.reply is not None:
                return  # each job is answered once
            pending.reply = reply
            self._release(pending)
            client = pending.job.client
        if query is not None:
            try:
                query.reply(key, self.auth.for_identity(client or "anon").seal(key, reply.encode()))
            except Exception as exc:  # the asker may be gone; the gateway goes on
                log.warning("reply to %s not sent: %s", reply.job_id, exc)
            finally:
                query.drop()

    def _release(self, p: Pending) -> None:
        with self._lock:
            self.pending_work -= p.work
            c = p.job.client
            self.client_work[c] = self.client_work.get(c, 0) - p.work
            if self.client_work[c] <= 0:
                del self.client_work[c]
            p.work = 0

    def on_query(self, query: zenoh.Query) -> None:
        try:
            key = str(query.key_expr)
            payload = query.payload.to_bytes() if query.payload is not None else b""
            with self._lock:
                self.counters.jobs += 1
            client = _claimed_client(payload)
            try:  # sealed with the key of the client it names: the client id is authenticated
                body = self.auth.for_identity(client).open(key, payload)
            except WireError as exc:
                with self._lock:
                    self.counters.unauthenticated += 1
                self._reply(query, key, QpuReply("", False, f"unauthenticated: {exc}", backend=self.backend.name),
                            client=client)
                return
            try:
                job = QpuJob.decode(body)
                if job.client != client:  # the id whose key checked the tag is the one that counts
                    raise WireError(f"client {job.client!r} is not the client {client!r} the tag was checked for")
                self._validate(job)
            except WireError as exc:
                with self._lock:
                    self.counters.errors += 1
                self._reply(query, key, QpuReply(_job_id(body), False, f"bad job: {exc}", backend=self.backend.name),
                            client=client)
                return
            self.submit(job, query, key)
        except Exception:  # no exception may leave a Zenoh callback
            log.exception("job intake failed")

    def submit(self, job: QpuJob, query: zenoh.Query | None = None, key: str = "") -> Pending:
        """Queue a decoded job, or answer it at once: over budget (error), busy (retry later)."""
        p = Pending(job, query, time.monotonic())
        circuits = circuit_count(job)
        work = job_work(circuits, job.shots)
        with self._lock:
            refusal = self._replay_refusal(job, time.time())
            if refusal is not None:
                self.counters.replays += 1
            elif work > self.max_job_work:
                self.counters.over_budget += 1
                refusal = (f"over budget: {work:.3g} shot-equivalents ({circuits} circuits x ({CIRCUIT_SHOTS} + "
                           f"{job.shots} shots)); this gateway takes at most {self.max_job_work:.3g} per job")
            elif self.pending_work + work > self.max_pending_work:
                self.counters.busy += 1
                refusal = "busy: the gateway's queue is full, retry later"
            elif self.client_work.get(job.client, 0) + work > self.client_share * self.max_pending_work:
                self.counters.busy += 1
                refusal = f"busy: client {job.client} holds its share of the gateway, retry later"
            else:
                p.work = work
                self.pending_work += work
                self.client_work[job.client] = self.client_work.get(job.client, 0) + work
        if refusal is not None:
            self._reply(query, key, QpuReply(job.job_id, False, refusal, backend=self.backend.name), p)
            return p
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

    def _replay_refusal(self, job: QpuJob, now: float) -> str | None:
        """Why `job` is refused as a replay (stale, asked before, or its client's memory full), or
        None, and then it is remembered whatever comes of it (under the gateway's lock)."""
        age = now - job.sent_at
        span = job.deadline_ms / 1000.0 + CLOCK_SKEW_S
        if age > span or age < -CLOCK_SKEW_S:
            return (f"stale: job {job.job_id} of client {job.client} was sent {age:.0f} s ago (a replay, or a "
                    f"clock more than {CLOCK_SKEW_S:.0f} s off); its deadline allows {span:.0f} s")
        if job.client not in self._asked and len(self._asked) >= MAX_CLIENTS:  # forget clients whose span passed
            self._asked = {c: ids for c, ids in self._asked.items() if max(ids.values(), default=0.0) >= now}
            if len(self._asked) >= MAX_CLIENTS:
                return f"busy: {len(self._asked)} clients have jobs in their replay span, retry later"
        asked = self._asked.setdefault(job.client, {})
        if job.job_id in asked:
            return f"replay: job {job.job_id} of client {job.client} was asked before"
        while asked and next(iter(asked.values())) < now:  # forgotten once no replay can pass the age check
            del asked[next(iter(asked))]
        if len(asked) >= REMEMBERED_PER_CLIENT:
            return f"busy: client {job.client} has {len(asked)} jobs in their replay span, retry later"
        asked[job.job_id] = job.sent_at + span
        return None

    def _validate(self, job: QpuJob) -> None:
        if job.shots == 0 and self.backend.runs_circuits:
            raise WireError(f"shots 0 asks for exact values; this gateway runs the {self.backend.name} backend")
        if self.backend.runs_circuits and self.packing(job.layout).count == 0:
            raise WireError(f"layout {job.layout} has no placement on {self.chip.name}")

    def _expired(self, p: Pending, now: float) -> bool:
        """Answer `p` with a timeout if its deadline has passed; whether it had."""
        if p.reply is not None:
            return True
        if now - p.received <= p.job.deadline_ms / 1000.0:
            return False
        with self._lock:
            self.counters.timeouts += 1
        self._reply(p.query, _key(p), QpuReply(p.job.job_id, False, f"timeout: deadline of {p.job.deadline_ms:.0f} ms "
                                               "passed before the job could finish", backend=self.backend.name), p)
        return True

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
        live = [p for p in batch if not self._expired(p, now)]
        if not self.backend.runs_circuits:
            for p in live:
                if self._expired(p, time.monotonic()):
                    continue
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
        done: list[tuple[Task, Distribution]] = []
        calls_of: dict[int, set[int]] = {i: set() for i in range(len(group))}
        n_calls = 0
        pos = 0
        simulated: list[tuple[Task, tuple[int, ...], int]] = []  # (task, placement, round): every call at once
        while pos < len(tasks):
            chunk, pos = self._next_call(group, tasks, pos, per_call)
            if not chunk:
                continue
            plcs = self.placements_for(layout, len(chunk))
            if self.backend.simulates:
                simulated += [(t, plcs[n % len(plcs)], n // len(plcs)) for n, t in enumerate(chunk)]
                if len(simulated) >= CHUNK_CIRCUITS:  # run what is gathered; deadlines checked before the next
                    done.extend(self._simulate(simulated, shots))
                    simulated = []
            else:
                call: Call = build_call(layout, [t.program for t in chunk], plcs, self.chip)
                out = self.backend.run(call, shots)
                done.extend(zip(chunk, self._mitigate(out, [s.placement for s in call.slots])))
            for t in chunk:
                calls_of[t.job].add(n_calls)
            n_calls += 1
            with self._lock:
                used = self.placement_circuits.setdefault(layout, {})
                for n in range(len(chunk)):  # circuit n of a call runs on placement n mod K (round n div K)
                    used[plcs[n % len(plcs)]] = used.get(plcs[n % len(plcs)], 0) + 1
                self.counters.calls += 1
                self.counters.circuits += len(chunk)
                self.counters.shots += shots
                self.counters.slots_used += len(chunk)
                self.counters.slots_offered += per_call
        if simulated:
            done.extend(self._simulate(simulated, shots))
        by_job: dict[int, tuple[list[Task], list[Distribution]]] = {i: ([], []) for i in range(len(group))}
        for t, d in done:
            by_job[t.job][0].append(t)
            by_job[t.job][1].append(d)
        for i, p in enumerate(group):
            if p.reply is not None:  # timed out while its batch ran
                continue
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

    def _next_call(self, group: list[Pending], tasks: list[Task], pos: int, per_call: int
                   ) -> tuple[list[Task], int]:
        """The next call's tasks from `pos` on (and the position after them): deadlines are checked
        first, and the tasks of expired jobs are left out of this and every later call."""
        now = time.monotonic()
        dead = {i for i, p in enumerate(group) if self._expired(p, now)}
        chunk: list[Task] = []
        while pos < len(tasks) and len(chunk) < per_call:
            if tasks[pos].job not in dead:
                chunk.append(tasks[pos])
            pos += 1
        return chunk, pos

    def _simulate(self, simulated: list[tuple[Task, tuple[int, ...], int]], shots: int
                  ) -> list[tuple[Task, Distribution]]:
        """One chunk of a simulating backend's circuits: (task, placement, round) each."""
        placed = [plc for _, plc, _ in simulated]
        out = self.backend.run_tasks([t for t, _, _ in simulated], placed, self.chip, shots,
                                     [r for _, _, r in simulated])
        return list(zip([t for t, _, _ in simulated], self._mitigate(out, placed)))

    def _mitigate(self, dists: list[Distribution], placements: list[tuple[int, ...]]) -> list[Distribution]:
        if self.correction is None:
            return dists
        return [self.correction.apply(d, plc) for d, plc in zip(dists, placements)]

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
        """The gateway's counters and its clients' work, to authenticated queries only
        (`RunAuth.query_token`), sealed."""
        try:
            key = str(query.key_expr)
            try:
                self.auth.check_query(key, None if query.payload is None else query.payload.to_bytes())
            except WireError as exc:
                with self._lock:
                    self.counters.unauthenticated += 1
                log.warning("ignored a stats query: %s", exc)
                return
            with self._lock:
                data = {**self.counters.to_dict(), "backend": self.backend.describe(), "chip": self.chip.describe(),
                        "packings": {k: v.describe() for k, v in self.packings.items()},
                        "pending_work": self.pending_work, "clients": dict(self.client_work)}
            query.reply(key, self.auth.seal(key, json.dumps(data).encode()))
        except Exception:
            log.exception("stats query failed")


def _claimed_client(payload: bytes) -> str:
    """The client id a job payload names (read before its tag is checked, only to know whose key
    checks it), "anon" when there is none."""
    try:
        obj = msgpack.unpackb(RunAuth.untagged(payload), raw=False)
        client = obj.get("client") if isinstance(obj, dict) else None
    except Exception:
        return "anon"
    return client if isinstance(client, str) and 0 < len(client) <= 96 else "anon"


def job_work(circuits: int, shots: int) -> int:
    """A job's price in shot-equivalents: each circuit CIRCUIT_SHOTS, each shot 1."""
    return circuits * (CIRCUIT_SHOTS + max(shots, 0))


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
