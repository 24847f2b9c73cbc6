"""The gateway's Zenoh server: a thin shell around its core (qpu_gateway/core.py).

A queryable on `qroute/<run>/qpu/jobs` takes :class:`QpuJob` payloads: the callback checks the
tag, decodes and validates the job (a job that fails gets an error reply at once) and submits it
to the core with a `respond` that seals the answer for the asking client and replies to its
query; the core's worker thread runs the batches. Counters answer authenticated queries on
`qroute/<run>/qpu/stats`.

With a secret (common/wire/auth.py: the gateway holds its service's secret, derived from the run
secret, not the run secret itself) a job must be sealed with the key of the client it names (its
identity key for the gateway, derived from that secret), so the per-client share is bound to who
sealed the job; replies are sealed with the same key. The budgets, replay memory and deadlines:
qpu_gateway/admission.py and qpu_gateway/execution.py.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable

import msgpack
import zenoh

from common.wire import keys
from common.wire.auth import RunAuth
from common.wire.messages import QpuJob, QpuReply, WireError
from qpu_gateway.core import Gateway

log = logging.getLogger(__name__)


class GatewayServer:
    """`gateway` served on a Zenoh session: jobs and statistics queries in, sealed replies out."""

    def __init__(self, gateway: Gateway, auth: RunAuth | None = None) -> None:
        self.gateway = gateway
        self.auth = auth or RunAuth(None)

    def _send(self, query: zenoh.Query, key: str, client: str) -> Callable[[QpuReply], None]:
        """A job's `respond`: its answer sealed with the asking client's key, then the query closed."""
        def respond(reply: QpuReply) -> None:
            try:
                query.reply(key, self.auth.for_identity(client).seal(key, reply.encode()))
            finally:
                query.drop()
        return respond

    def on_query(self, query: zenoh.Query) -> None:
        gw = self.gateway
        try:
            key = str(query.key_expr)
            payload = query.payload.to_bytes() if query.payload is not None else b""
            gw.note("jobs")
            client = _claimed_client(payload)
            respond = self._send(query, key, client)
            try:  # sealed with the key of the client it names: the client id is authenticated
                body = self.auth.for_identity(client).open(key, payload)
            except WireError as exc:
                gw.note("unauthenticated")
                _answer(respond, QpuReply("", False, f"unauthenticated: {exc}", backend=gw.backend.name))
                return
            try:
                job = QpuJob.decode(body)
                if job.client != client:  # the id whose key checked the tag is the one that counts
                    raise WireError(f"client {job.client!r} is not the client {client!r} the tag was checked for")
                gw.validate(job)
            except WireError as exc:
                gw.note("errors")
                _answer(respond, QpuReply(_job_id(body), False, f"bad job: {exc}", backend=gw.backend.name))
                return
            gw.submit(job, respond)
        except Exception:  # no exception may leave a Zenoh callback
            log.exception("job intake failed")

    def on_stats(self, query: zenoh.Query) -> None:
        """The gateway's counters and its clients' work, to authenticated queries only
        (`RunAuth.query_token`), sealed."""
        try:
            key = str(query.key_expr)
            try:
                self.auth.check_query(key, None if query.payload is None else query.payload.to_bytes())
            except WireError as exc:
                self.gateway.note("unauthenticated")
                log.warning("ignored a stats query: %s", exc)
                return
            query.reply(key, self.auth.seal(key, json.dumps(self.gateway.stats()).encode()))
        except Exception:
            log.exception("stats query failed")

    def serve(self, session: zenoh.Session, run_id: str) -> None:
        """Declare the queryables and a liveliness token; run the core's worker until its `stop` is set."""
        gw = self.gateway
        token = session.liveliness().declare_token(keys.alive(run_id, "gateway", "0"))
        q_jobs = session.declare_queryable(keys.qpu_jobs(run_id), self.on_query)
        q_stats = session.declare_queryable(keys.qpu_stats(run_id), self.on_stats)
        last_log = time.monotonic()
        worker = threading.Thread(target=gw.serve_forever, name="gateway-worker", daemon=True)
        worker.start()
        try:
            while not gw.stop.is_set():
                time.sleep(0.2)
                if time.monotonic() - last_log > 30:
                    last_log = time.monotonic()
                    c = gw.counters.to_dict()
                    log.info("queue %d, %d jobs answered, %d calls, %d circuits, %d shots, utilisation %.0f%%",
                             c["queue_depth"], c["answered"], c["calls"], c["circuits"], c["shots"],
                             100 * c["utilisation"])
        finally:
            gw.stop.set()
            worker.join(timeout=10)
            q_jobs.undeclare()
            q_stats.undeclare()
            token.undeclare()


def _answer(respond: Callable[[QpuReply], None], reply: QpuReply) -> None:
    try:
        respond(reply)
    except Exception as exc:  # the asker may be gone; the gateway goes on
        log.warning("reply to %s not sent: %s", reply.job_id or "a job", exc)


def _claimed_client(payload: bytes) -> str:
    """The client id a job payload names (read before its tag is checked, only to know whose key
    checks it), "anon" when there is none."""
    try:
        obj = msgpack.unpackb(RunAuth.untagged(payload), raw=False)
        client = obj.get("client") if isinstance(obj, dict) else None
    except Exception:
        return "anon"
    return client if isinstance(client, str) and 0 < len(client) <= 96 else "anon"


def _job_id(payload: bytes) -> str:
    """The job id of a payload that failed to decode, when it can still be read."""
    try:
        obj = msgpack.unpackb(payload, raw=False)
        if isinstance(obj, dict) and isinstance(obj.get("job_id"), str):
            return obj["job_id"][:128]
    except Exception:
        pass
    return ""
