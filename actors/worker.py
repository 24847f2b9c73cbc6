"""An actor's Zenoh shell: samples episodes under the newest policy it has and rolls out the baseline
policy (greedy or sampled), through its core (actors/core.py: models, weights, one batch).

Weights arrive on the run's weights key (and, at start, from a query to it). Every weights and
acknowledgement payload must carry the run's tag (common/wire/auth.py) for the key it came on
(checked when the actor holds the run secret) and the learner's signature (with its public key:
an actor given only its own identity key, as launch.local starts them, checks that alone); its
rollouts, queries and gateway jobs are sealed with its own identity key;
the actor loads a version only when it is newer than the one it holds, and only weights whose
model hash equals its configuration's and whose tensors have its model's names, shapes and
dtypes and are finite (checked on every message, not only the first). It sends one
:class:`RolloutBatch` per `batch_size` instances, numbered 0, 1, 2, ... within its incarnation,
and keeps at most `max_inflight` batches that the learner has not acknowledged yet
(acknowledgements come on the run's acks key), so actors never run far ahead of the learner on a
small machine. It stops on SIGTERM, after `max_batches`, or on the learner's final word (acks
marked final, sent when the learner finishes or is stopped; authenticated as every ack).

A learner out of reach is not a learner gone: when its liveliness token (`alive/learner/0`)
goes away and neither a liveliness query nor an authenticated weights query finds it, the actor
keeps its weights, sends nothing (a batch sent into a partition is lost) and asks again every
`learner_grace` seconds; when the learner is back it resends the batches the learner has not
acknowledged (at most `max_inflight`; one the learner had is refused as a duplicate, counted
once) and carries on. It stops after `learner_timeout` seconds without the learner. A peer that
declares and withdraws a token of the learner's name stops nobody.
"""

from __future__ import annotations

import json
import logging
import threading
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import zenoh

from actors.core import ActorCore, GatewayFor, Unacked
from common.config import Config
from common.errors import ConfigError
from common.quantum.remote import GatewayCancelled
from common.rerun_log import Recorder
from common.vrp import stream_seed
from common.wire import keys
from common.wire.auth import RunAuth
from common.wire.messages import AckMessage, WireError
from common.wire.protocol import Stream, ack_key
from common.wire.signing import LearnerVerifier, strip_signature

log = logging.getLogger(__name__)

ACK_ASK_S = 2.0  # waiting this long for an acknowledgement, the actor asks the learner for its latest acks


@dataclass
class ActorOptions:
    run_id: str
    actor_id: str
    incarnation: int = 0
    max_inflight: int = 1
    ack_timeout: float = 10.0
    join_timeout: float = 60.0
    max_batches: int | None = None
    weights_every: int = 1  # load new weights at most every this many batches (forces lag when > 1)
    learner_grace: float = 3.0  # seconds each ask for a learner whose token went away may take
    learner_timeout: float = 120.0  # seconds without a reachable learner before the actor stops
    route_every: int = 10  # log the latest sampled route to Rerun every this many batches


class Actor:
    def __init__(self, session: zenoh.Session, opts: ActorOptions, cfg: Config | None = None,
                 gateway_for: GatewayFor | None = None, auth: RunAuth | None = None,
                 recorder: Recorder | None = None, learner_key: LearnerVerifier | None = None) -> None:
        """`learner_key`: the learner's public key; with it, weights and acks must carry the
        learner's signature (common/wire/signing.py), and an earlier learner life's are refused."""
        self.session = session
        self.opts = opts
        self.auth = auth or RunAuth(None)
        self.own = self.auth.for_identity(opts.actor_id)  # what it says is sealed with its own identity key
        self.learner_key = learner_key
        self.stop = threading.Event()
        self.recorder = recorder or Recorder(None, f"actor-{opts.actor_id}")
        self.core = ActorCore(opts.actor_id, opts.incarnation, cfg, gateway_for, self.recorder, self.stop)
        self._learner_gone: float | None = None  # when the learner's token went away (unconfirmed)
        self.unacked = Unacked(opts.max_inflight)  # what the learner has not acknowledged: credit and resends
        self.sent = 0
        self.timing = {"wait_s": 0.0, "load_s": 0.0, "rollout_s": 0.0, "send_s": 0.0}
        self.learner_seen = False
        self._source = ack_key(opts.actor_id, opts.incarnation)
        self._num = zlib.crc32(opts.actor_id.encode())

    # ------------------------------------------------------------------ callbacks (zenoh threads)
    def _offer(self, payload: bytes, key: str) -> bool:
        """A weights payload received on `key`, authenticated, to the core (which takes it if newer)."""
        try:
            if key not in (keys.weights(self.opts.run_id), keys.baseline(self.opts.run_id)):
                raise WireError(f"weights on an unexpected key {key}")
            body, life = self._open_learners(key, payload)
            return self.core.offer(body, life, "policy" if key == keys.weights(self.opts.run_id) else "baseline")
        except WireError as exc:
            self.core.reject("weights", exc)
        except Exception as exc:  # no exception may leave a Zenoh callback
            self.core.reject("weights", f"{type(exc).__name__}: {exc}")
        return False

    def _on_weights(self, sample: zenoh.Sample) -> None:
        self._offer(sample.payload.to_bytes(), str(sample.key_expr))

    def _open_learners(self, key: str, payload: bytes) -> tuple[bytes, int]:
        """The body and learner life of a weights or acks payload: the run tag checked, then, with a
        learner key, the learner's signature (without one: life 0, any signature unchecked)."""
        if self.auth.holds_run_secret or not self.auth.enabled:
            body = self.auth.open(key, payload)
        else:  # only its own identity key: the run tag is not its to check; the signature is (required at start)
            body = RunAuth.untagged(payload)
        if self.learner_key is None:  # believed on the run tag alone (said at start); a signature is cut off
            return strip_signature(body), 0
        return self.learner_key.open(key, body)

    def _on_acks(self, sample: zenoh.Sample) -> None:
        self._take_acks(sample.payload.to_bytes())

    def _take_acks(self, payload: bytes) -> None:
        """An acks payload, from the subscription or an answer to `_ask_acks`."""
        try:
            body, life = self._open_learners(keys.acks(self.opts.run_id), payload)
            msg = AckMessage.decode(body)
        except WireError as exc:
            self.core.reject("acks", exc)
            return
        except Exception as exc:
            self.core.reject("acks", f"{type(exc).__name__}: {exc}")
            return
        seq = msg.acks.get(self._source)  # None: it acknowledges others (its life still counts)
        current = self.core.note_ack(life, None if seq is None else msg.version)
        if current and seq is not None:
            self.unacked.ack(seq)
        if current and msg.final:
            log.info("the learner's final word: the run is over")
            self.stop.set()

    def _on_learner(self, sample: zenoh.Sample) -> None:
        if str(sample.key_expr) != keys.alive(self.opts.run_id, "learner", "0"):
            return  # only the learner's own token counts
        if sample.kind == zenoh.SampleKind.PUT:
            self.learner_seen = True
            self._learner_gone = None
        elif self.learner_seen and self._learner_gone is None:
            log.info("the learner's token went away: checking that it is gone")
            self._learner_gone = time.monotonic()

    def _learner_reachable(self) -> bool:
        """Whether a learner whose token went away answers: a token of its name, or an
        authenticated weights answer within `learner_grace` s."""
        key = keys.alive(self.opts.run_id, "learner", "0")
        try:
            if any(r.ok is not None for r in self.session.liveliness().get(key, timeout=1.0)):
                return True
        except Exception:  # a session without a route to anyone: not reachable
            pass
        return self._fetch(keys.weights(self.opts.run_id), timeout=self.opts.learner_grace)

    def _await_learner(self) -> bool:
        """Called from the main loop: True at once while the learner's token is there; after it went
        away, block (sending nothing) until the learner answers again (True, the unacknowledged
        batches resent), its final word or SIGTERM comes, or `learner_timeout` s pass (False)."""
        if self._learner_gone is None:
            return not self.stop.is_set()
        said = False
        self.stop.wait(1.0)  # a learner that finishes withdraws its token as its final word comes
        while not self.stop.is_set():
            since = self._learner_gone
            if since is None or self._learner_reachable():
                self._learner_gone = None
                log.info("the learner is there%s", " again: carrying on" if said else "")
                self._resend()
                return not self.stop.is_set()
            if self.stop.is_set():
                break
            waited = time.monotonic() - since
            if waited > self.opts.learner_timeout:
                log.warning("no learner for %.0f s: stopping", waited)
                self.stop.set()
                break
            if not said:
                log.warning("the learner is out of reach: keeping version %d, sending nothing, asking again every "
                            "%.0f s (giving up after %.0f s)", self.core.version, self.opts.learner_grace,
                            self.opts.learner_timeout)
                said = True
            self.stop.wait(self.opts.learner_grace)
        return False

    def _ask_acks(self) -> None:
        """The learner's latest acks, asked for (the one that would free this actor may have been
        published before the learner knew its subscription again, after a partition)."""
        key = keys.acks(self.opts.run_id)
        try:
            for reply in self.session.get(key, payload=self.own.query_token(key), timeout=1.0):
                if reply.ok is not None:
                    self._take_acks(reply.ok.payload.to_bytes())
        except Exception as exc:  # no route yet: the next ask, or the ack timeout
            log.debug("asking for the acks failed: %s", exc)

    def _resend(self) -> None:
        """The batches sent but not acknowledged, again (the learner refuses one it had: a duplicate)."""
        for payload in self.unacked.to_resend():
            self.session.put(keys.rollouts(self.opts.run_id, self.opts.actor_id), payload)

    def _fetch(self, key: str, timeout: float = 2.0) -> bool:
        """Query `key`; True when an authentic weights payload came back."""
        got = False
        for reply in self.session.get(key, payload=self.own.query_token(key), timeout=timeout):
            if reply.ok is not None:
                got |= self._offer(reply.ok.payload.to_bytes(), str(reply.ok.key_expr))
        return got

    # ------------------------------------------------------------------ main loop
    def run(self) -> int:
        o, s, core = self.opts, self.session, self.core
        token = s.liveliness().declare_token(keys.alive(o.run_id, "actor", o.actor_id))
        subs = [s.declare_subscriber(keys.weights(o.run_id), self._on_weights),
                s.declare_subscriber(keys.baseline(o.run_id), self._on_weights),
                s.declare_subscriber(keys.acks(o.run_id), self._on_acks),
                s.liveliness().declare_subscriber(keys.alive(o.run_id, "learner"), self._on_learner, history=True)]
        rollout_key = keys.rollouts(o.run_id, o.actor_id)
        pub = s.declare_publisher(rollout_key)
        try:
            if not self._join():
                raise ConfigError(f"no weights from a learner of run {o.run_id!r} within {o.join_timeout:.0f} s "
                                  "(is the learner running, and --connect pointing at it?)")
            core.apply_pending()
            log.info("actor %s (incarnation %d) joined at policy version %d", o.actor_id, o.incarnation, core.version)
            sample_seed = stream_seed(core.cfg.train.seed if core.cfg else 0, Stream.ACTOR_SAMPLE, self._num,
                                      o.incarnation)
            sampler = torch.Generator().manual_seed(sample_seed)
            seq = 0
            while not self.stop.is_set() and (o.max_batches is None or seq < o.max_batches):
                if not self._await_learner():
                    break
                t0 = time.perf_counter()
                if not self._wait_credit(seq):  # first: the acknowledgement follows the newer weights
                    break
                t1 = time.perf_counter()
                if seq % o.weights_every == 0:
                    core.apply_pending()
                t2 = time.perf_counter()
                try:
                    batch = core.rollout(seq, sampler)
                except GatewayCancelled:
                    log.info("stopping: batch %d abandoned at the gateway", seq)
                    break
                t3 = time.perf_counter()
                payload = self.own.seal(rollout_key, batch.encode())
                self.unacked.sent(seq, payload)
                pub.put(payload)
                t4 = time.perf_counter()
                for k, dt in (("wait_s", t1 - t0), ("load_s", t2 - t1), ("rollout_s", t3 - t2), ("send_s", t4 - t3)):
                    self.timing[k] += dt
                if seq % max(1, o.route_every) == 0:
                    i = batch.inst
                    self.recorder.route(f"actors/{o.actor_id}/route", i.locs[0], i.demand[0], float(i.capacity[0]),
                                        batch.actions[0], float(batch.cost[0]), batch.policy_version, i.split)
                seq += 1
                self.sent = seq
        finally:
            pub.undeclare()
            for sub in subs:
                sub.undeclare()
            token.undeclare()
        log.info("actor %s stopped after %d batches (%d weight loads, last version %d)", o.actor_id, self.sent,
                 core.loads, core.version)
        return 0

    def _join(self) -> bool:
        end = time.monotonic() + self.opts.join_timeout
        while time.monotonic() < end and not self.stop.is_set():
            self._fetch(keys.weights(self.opts.run_id))
            if self.core.pending_version() >= 0:
                self._fetch(keys.baseline(self.opts.run_id))
                return True
            time.sleep(0.2)
        return False

    def _wait_credit(self, seq: int) -> bool:
        """Block while `max_inflight` batches are unacknowledged (at most `ack_timeout` s)."""
        end = time.monotonic() + self.opts.ack_timeout
        ask = time.monotonic() + ACK_ASK_S
        while self.unacked.waiting(seq):
            if self._learner_gone is not None:
                if not self._await_learner():
                    return False
                end = time.monotonic() + self.opts.ack_timeout  # the acks of the resent batches
            if time.monotonic() > ask:
                self._ask_acks()
                ask = time.monotonic() + ACK_ASK_S
            if self.stop.is_set():
                return False
            if time.monotonic() > end:
                log.info("no acknowledgement for %.0f s: sending anyway", self.opts.ack_timeout)
                break
            time.sleep(0.002)
        # The weights of the acknowledging version were published before the ack, but a large
        # payload can be delivered a moment after a small one: wait for them (bounded).
        end = time.monotonic() + 1.0
        while time.monotonic() < end and not self.stop.is_set():
            if max(self.core.version, self.core.pending_version()) >= self.core.acked_version:
                break
            time.sleep(0.001)
        return True

    def stats(self) -> dict[str, Any]:
        c = self.core
        return {"actor": self.opts.actor_id, "incarnation": self.opts.incarnation, "sent": self.sent,
                "resent": self.unacked.resent,
                "loads": c.loads, "version": c.version, "timing": self.timing, "rejected": dict(c.rejected)}


def write_stats(path: Path, stats: dict[str, Any]) -> None:
    """An actor's counters as JSON, written whole or not at all (atomic rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(stats))
    tmp.replace(path)
