"""A client for the QPU gateway: evaluate a layer's quantum heads on hardware (or a simulator).

    client = GatewayClient(session, run_id, JobOptions(layout="line6", shots=500))
    values, stderr, stats = client.evaluate(keys, queries)    # [H, n, 3] -> [H, n, n, 2]

Used by actors and `launch.eval` with `--qpu-gateway`: the policy's quantum heads then take their
expectation values from the gateway instead of the analytic path (inference only).

At most `max_inflight` jobs are outstanding at once (below the gateway's queue limit, 256 by
default); a `busy` or `timeout` answer, or none at all (a gateway restarting), is retried with
exponential backoff (50 ms doubling to 2 s; at most `retries` times and `timeout_s` seconds per
job); any other error reply is a GatewayError. A gateway that dies with queries in flight may
leave them unanswered until their timeout; the client watches the gateways' liveliness tokens,
and when one goes away it gives up on the queries sent before and sends them again (to the
gateway that restarts, or another), instead of waiting out `timeout_s` on each. Setting the
`cancel` event (an actor's stop) ends a batch in flight within a tenth of a second with
GatewayCancelled. Jobs and replies carry the run's tag (common/wire/auth.py) when the run has a
secret; a reply must answer the job's id with finite values of the job's shape.
"""

from __future__ import annotations

import itertools
import logging
import os
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
import zenoh

from common.errors import QrouteError
from common.wire import keys as wire_keys
from common.wire.auth import RunAuth
from common.wire.messages import QpuJob, QpuReply, WireError
from common.wire.protocol import LAYOUTS

log = logging.getLogger(__name__)
RETRYABLE = ("busy", "timeout")
NO_ANSWER = "no answer from a QPU gateway"
CANCELLED = "gateway batch abandoned: the client is stopping"
PROGRESS_EVERY_S = 5.0  # a batch of jobs that takes longer logs its progress and an estimate this often


class GatewayError(QrouteError):
    """The gateway answered with an error, or did not answer in time."""


class GatewayCancelled(GatewayError):
    """The client's `cancel` event was set while jobs were in flight."""


class _Replies:
    """One query's replies, handed over by a zenoh callback so that waiting for them can be cut
    short (iterating zenoh's own channel blocks in native code, where no signal handler runs)."""

    _END = object()

    def __init__(self) -> None:
        self._q: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self.gone_at_send = 0  # the client's count of departed gateways when the query went out

    @classmethod
    def of(cls, replies: list[Any]) -> _Replies:
        """A query over with these replies (for tests of the client's intake)."""
        r = cls()
        for x in replies:
            r._q.put(x)
        r._q.put(cls._END)
        return r

    def handler(self) -> zenoh.handlers.Callback[Any]:
        return zenoh.handlers.Callback(self._q.put, lambda: self._q.put(self._END))

    def next(self, cancel: threading.Event | None, abandoned: Callable[[], bool] | None = None) -> Any:
        """The next reply, None when the query is over (or `abandoned()`: its gateway went away);
        GatewayCancelled once `cancel` is set."""
        while True:
            if cancel is not None and cancel.is_set():
                raise GatewayCancelled(CANCELLED)
            if abandoned is not None and self._q.empty() and abandoned():
                return None
            try:
                item = self._q.get(timeout=0.1)
            except queue.Empty:
                continue
            return None if item is self._END else item


@dataclass
class JobOptions:
    """What a client's jobs ask for and how it waits for them."""

    layout: str = "line6"
    orientation: str = "QK"
    shots: int = 500
    deadline_ms: float = 60_000.0  # the gateway answers "timeout" past it
    timeout_s: float = 120.0  # per job, retries included
    max_inflight: int = 32  # jobs outstanding at once
    retries: int = 60
    backoff_s: float = 0.05  # doubling to 2 s


class GatewayClient:
    _ids = itertools.count()

    def __init__(self, session: zenoh.Session, run_id: str, options: JobOptions | None = None,
                 auth: RunAuth | None = None, client: str = "anon", cancel: threading.Event | None = None,
                 on_progress: Callable[[int, int, float], None] | None = None) -> None:
        """`cancel`: set, the batch in flight ends with GatewayCancelled (an actor's stop);
        `on_progress(answered, total, seconds)`: called about once a second during a batch of jobs
        (the actors show it in Rerun) and at its end."""
        o = options or JobOptions()
        self.session = session
        self.run_id = run_id
        self.key = wire_keys.qpu_jobs(run_id)
        self.layout, self.orientation, self.shots = o.layout, o.orientation, o.shots
        self.deadline_ms, self.timeout_s = o.deadline_ms, o.timeout_s
        self.auth = (auth or RunAuth(None)).for_identity(client)  # jobs and replies: the client's own key
        self.client = wire_keys.check_chunk(client, "client id")
        self.max_inflight, self.retries, self.backoff_s = max(1, o.max_inflight), max(0, o.retries), o.backoff_s
        self.history: deque[dict[str, Any]] = deque(maxlen=1024)  # stats of the latest answered jobs
        self.retried = 0
        self.on_progress = on_progress
        self.cancel = cancel
        self.gateways_gone = 0  # liveliness tokens of the run's gateways that went away
        if session is not None:
            self._gateways = session.liveliness().declare_subscriber(
                wire_keys.alive(run_id, "gateway"), self._on_gateway_liveliness, history=False)

    def _on_gateway_liveliness(self, sample: zenoh.Sample) -> None:
        try:
            if sample.kind == zenoh.SampleKind.DELETE:
                self.gateways_gone += 1
                log.info("a QPU gateway of run %s went away: its unanswered jobs are sent again", self.run_id)
        except Exception:
            log.exception("gateway liveliness callback failed")

    def evaluate(self, key_angles: torch.Tensor, query_angles: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]]:
        return self.evaluate_many([(key_angles, query_angles)])[0]

    def evaluate_many(self, jobs: list[tuple[torch.Tensor, torch.Tensor]]
                      ) -> list[tuple[torch.Tensor, torch.Tensor, dict[str, Any]]]:
        """Send up to `max_inflight` jobs at once (so the gateway can pack them into shared calls),
        collect in order, retry busy / timed-out ones with backoff."""
        results: list[Any] = [None] * len(jobs)
        todo = deque(range(len(jobs)))
        tries = [0] * len(jobs)
        first_sent = [0.0] * len(jobs)
        inflight: dict[int, tuple[str, Any]] = {}
        started = last_note = last_shown = time.monotonic()
        done = 0
        while todo or inflight:
            now = time.monotonic()
            if self.on_progress is not None and now - last_shown >= 1.0:
                last_shown = now
                self._progress(done, len(jobs), now - started)
            if now - last_note >= PROGRESS_EVERY_S and done:  # a slow gateway: say how far, and how long yet
                last_note = now
                left = (now - started) / done * (len(jobs) - done)
                log.info("gateway (%s, %d shots): %d/%d jobs answered in %.0f s, about %.0f s left", self.layout,
                         self.shots, done, len(jobs), now - started, left)
            while todo and len(inflight) < self.max_inflight:
                i = todo.popleft()
                if tries[i] == 0:
                    first_sent[i] = time.monotonic()
                inflight[i] = self._send(*jobs[i])
            i = next(iter(inflight))
            job_id, handle = inflight.pop(i)
            shape = tuple(jobs[i][0].shape)
            outcome, value = self._collect(job_id, handle, shape)
            if outcome == "ok":
                results[i] = value
                done += 1
                continue
            tries[i] += 1
            spent = time.monotonic() - first_sent[i]
            if tries[i] > self.retries or spent > self.timeout_s:
                if value == NO_ANSWER:
                    raise GatewayError(f"no QPU gateway serves run {self.run_id} (nothing answered on {self.key} in "
                                       f"{spent:.0f} s, {tries[i]} tries; start python -m qpu_gateway --run-id "
                                       f"{self.run_id})")
                raise GatewayError(f"gateway on {self.key}: {value} (after {tries[i]} tries in {spent:.0f} s)")
            self.retried += 1
            delay = min(2.0, self.backoff_s * 2 ** (tries[i] - 1))
            log.info("gateway job %s: %s; retrying in %.2f s (%d/%d)", job_id, value, delay, tries[i], self.retries)
            if self.cancel is None:
                time.sleep(delay)
            elif self.cancel.wait(delay):
                raise GatewayCancelled(CANCELLED)
            todo.append(i)
        if self.on_progress is not None:
            self._progress(len(jobs), len(jobs), time.monotonic() - started)
        return results

    def _progress(self, done: int, total: int, seconds: float) -> None:
        assert self.on_progress is not None
        try:
            self.on_progress(done, total, seconds)
        except Exception as exc:  # a display must never fail a batch
            log.warning("gateway progress display: %s", exc)

    def _send(self, key_angles: torch.Tensor, query_angles: torch.Tensor) -> tuple[str, Any]:
        job_id = f"{self.client}-{os.getpid()}-{next(self._ids)}"
        job = QpuJob(job_id, self.layout, self.orientation, self.shots, self.deadline_ms,
                     key_angles.detach().double().cpu(), query_angles.detach().double().cpu(), self.client)
        payload = self.auth.seal(self.key, job.encode())
        replies = _Replies()
        replies.gone_at_send = self.gateways_gone
        self.session.get(self.key, replies.handler(), payload=payload, timeout=self.timeout_s)
        return job_id, replies

    def _collect(self, job_id: str, replies: _Replies, shape: tuple[int, ...]) -> tuple[str, Any]:
        """("ok", (values, stderr, stats)) or ("retry", why); GatewayError for a final error."""
        def abandoned() -> bool:  # a gateway went away since the job was sent: send it again
            return self.gateways_gone != replies.gone_at_send

        while (r := replies.next(self.cancel, abandoned)) is not None:
            if r.ok is None:
                continue
            try:
                rep = QpuReply.decode(self.auth.open(self.key, r.ok.payload.to_bytes()))
            except WireError as exc:
                log.warning("ignored a gateway reply: %s", exc)
                continue
            if rep.job_id != job_id:
                continue
            if not rep.ok or rep.values is None or rep.stderr is None:
                if rep.error.startswith(RETRYABLE):
                    return "retry", rep.error
                raise GatewayError(f"gateway: {rep.error}")
            h, n = shape[0], shape[1]
            if tuple(rep.values.shape) != (h, n, n, 2) or tuple(rep.stderr.shape) != (h, n, n, 2):
                raise GatewayError(f"gateway: values shaped {list(rep.values.shape)} for a job of {h} heads x "
                                   f"{n} nodes")
            self.history.append({**(rep.stats or {}), "backend": rep.backend})
            return "ok", (rep.values, rep.stderr, rep.stats or {})
        return "retry", NO_ANSWER


def attach_gateway(policy: torch.nn.Module, client: GatewayClient | None) -> int:
    """Route every quantum head of `policy` through `client` (None: back to the analytic path).
    Each layer sends one job per instance of the batch, all at once. Returns the heads attached
    (0 with `client` None: each head is back on its exact, analytic path)."""
    from common.model.attention import QuantumCompat

    n = 0
    for m in policy.modules():
        if isinstance(m, QuantumCompat):
            if client is None:
                m.expectations = None
            else:
                def run(key: torch.Tensor, query: torch.Tensor, c: GatewayClient = client) -> torch.Tensor:
                    out = c.evaluate_many([(key[b], query[b]) for b in range(key.shape[0])])
                    return torch.stack([v for v, _, _ in out])
                m.expectations = run
                n += 1
    return n


def add_qpu_args(ap: Any) -> None:
    g = ap.add_argument_group("hardware-in-the-loop (QPU gateway)")
    g.add_argument("--qpu-gateway", default=None, metavar="RUN_ID",
                   help="evaluate the quantum heads on the QPU gateway serving this run id")
    g.add_argument("--qpu-layout", default="line6", choices=LAYOUTS)
    g.add_argument("--qpu-shots", type=int, default=500)
    g.add_argument("--qpu-timeout", type=float, default=120.0, help="seconds to wait for one job's answer")
