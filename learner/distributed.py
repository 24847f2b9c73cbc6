"""The distributed learner: rollout batches in over Zenoh, versioned weights out.

The learner owns a :class:`~learner.trainer.Trainer` (the same policy, update, baseline, epoch
bookkeeping and checkpoints as serial mode) and feeds it the actors' batches:

- every payload goes through the trainer's :class:`~learner.intake.Intake` (authentication,
  decoding, the routes replayed through the env, costs recomputed, the actor id bound to the key,
  (actor, incarnation, sequence number) handled at most once, staleness); a rejected payload is
  one log line and a counter by reason, never an exception;
- a batch whose policy version lags the learner's by more than `max_policy_lag` is dropped and
  counted; the rest are weighted by the truncated importance ratio `min(1, p_theta / p_theta_v)`
  of the routes' log-likelihood recomputed under the current weights;
- after each update the weights are published (every `publish_every` versions) -- never when
  they are not finite -- then the acknowledgements (on their own small key) that actors use for
  flow control; the latest weights also answer queries on the weights key, so a late-joining
  actor gets them at once; every payload is sealed with the run secret (common/wire/auth.py);
- an epoch is `batches_per_epoch` accepted updates; at its end the baseline rule runs as in
  serial mode and, when the baseline changes, its weights are published on the baseline key;
- checkpoints every `checkpoint_every` versions, at every epoch end and on shutdown, whatever
  ended the loop.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from common.wire import keys
from common.wire.auth import RunAuth
from common.wire.messages import AckMessage, WeightsMessage
from learner.runfiles import write_json
from learner.trainer import Trainer

log = logging.getLogger(__name__)


@dataclass
class Counters:
    received: dict[str, int] = field(default_factory=lambda: defaultdict(int))  # per source, admitted batches
    accepted: int = 0
    skipped: int = 0  # admitted, but the update was skipped (non-finite loss or gradient)
    overflow: int = 0


class DistributedLearner:
    def __init__(self, trainer: Trainer, session: zenoh.Session, run_id: str, publish_every: int = 1,
                 checkpoint_every: int = 100, queue_size: int = 256, auth: RunAuth | None = None) -> None:
        self.t = trainer
        self.session = session
        self.run_id = run_id
        self.auth = auth or RunAuth(None)
        self.intake = trainer.intake
        self.intake.auth = self.auth
        self.publish_every = max(1, publish_every)
        self.checkpoint_every = max(1, checkpoint_every)
        self.counters = Counters()
        self.acks: dict[str, int] = {}
        self.actors_alive: set[str] = set()
        self.stop = threading.Event()
        self._inbox: queue.Queue[tuple[str, bytes]] = queue.Queue(maxsize=queue_size)
        self._lock = threading.Lock()
        self._latest: dict[str, bytes] = {}
        self.timing: dict[str, float] = defaultdict(float)  # update_s, publish_s, epoch_end_s, wall_s
        self._restore(trainer.extra_state.get("learner", {}))

    # ------------------------------------------------------------------ state in checkpoints
    def _restore(self, state: dict[str, Any]) -> None:
        self.acks = {str(k): int(v) for k, v in state.get("acks", {}).items()}
        for k, v in state.get("received", {}).items():
            self.counters.received[str(k)] = int(v)
        for name in ("accepted", "skipped", "overflow"):
            setattr(self.counters, name, int(state.get(name, 0)))
        self.intake.restore(state)

    def _snapshot(self) -> None:
        c, i = self.counters, self.intake
        self.t.extra_state["learner"] = {"acks": dict(self.acks), "received": dict(c.received), "accepted": c.accepted,
                                         "skipped": c.skipped, "overflow": c.overflow, "stale": i.stale,
                                         "duplicates": i.duplicates, "rejected": dict(i.rejected)}

    def checkpoint(self) -> Path | None:
        self._snapshot()
        return self.t.save()

    def counts(self) -> dict[str, Any]:
        c = self.counters
        return {"received": dict(c.received), "accepted": c.accepted, "skipped_steps": c.skipped,
                "overflow": c.overflow, **self.intake.to_dict(), "numeric": dict(self.t.numeric),
                "write_failures": self.t.write_failures}

    # ------------------------------------------------------------------ zenoh callbacks (other threads)
    def _on_rollout(self, sample: zenoh.Sample) -> None:
        try:
            self._inbox.put_nowait((str(sample.key_expr), sample.payload.to_bytes()))
        except queue.Full:
            with self._lock:
                self.counters.overflow += 1
        except Exception:  # no exception may leave a Zenoh callback
            log.exception("rollout callback failed")

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            key = str(query.key_expr)
            kind = "baseline" if key.endswith("/baseline") else "policy"
            with self._lock:
                payload = self._latest.get(kind)
            if payload is not None:
                query.reply(keys.weights(self.run_id) if kind == "policy" else keys.baseline(self.run_id), payload)
        except Exception:
            log.exception("weights query failed")

    def _on_actor_liveliness(self, sample: zenoh.Sample) -> None:
        actor = keys.last_chunk(str(sample.key_expr))
        if sample.kind == zenoh.SampleKind.PUT:
            self.actors_alive.add(actor)
            log.info("actor %s joined (%d alive)", actor, len(self.actors_alive))
        else:
            self.actors_alive.discard(actor)
            log.info("actor %s left (%d alive)", actor, len(self.actors_alive))

    # ------------------------------------------------------------------ publishing
    def _weights_message(self, kind: str) -> WeightsMessage:
        t = self.t
        frozen = t.baseline.frozen_policy()
        module = t.policy if kind == "policy" else frozen
        assert module is not None
        return WeightsMessage(kind, t.version if kind == "policy" else t.baseline.updates, t.cfg.model_hash(),
                              t.baseline.updates, dict(module.state_dict()), t.baseline.needs_rollout,
                              t.cfg.to_dict())

    def publish(self, kind: str = "policy") -> None:
        """Publish the policy (or baseline) weights, sealed; non-finite weights are refused (the
        trainer restores its newest intact checkpoint's) and the restored ones go out instead."""
        if kind == "baseline" and self.t.baseline.frozen_policy() is None:
            return
        if not self.t.weights_finite():
            self.t.refuse_nonfinite("publication")
        key = keys.weights(self.run_id) if kind == "policy" else keys.baseline(self.run_id)
        payload = self.auth.seal(key, self._weights_message(kind).encode())
        with self._lock:
            self._latest[kind] = payload
        self.session.put(key, payload)

    def publish_acks(self) -> None:
        key = keys.acks(self.run_id)
        self.session.put(key, self.auth.seal(key, AckMessage(self.t.version, dict(self.acks)).encode()))

    # ------------------------------------------------------------------ one batch
    def handle(self, payload: bytes, key: str) -> str:
        """Judge and apply one payload received on `key`; returns what happened: accepted, stale,
        duplicate, skipped (the update's numeric guard) or the intake's rejection reason."""
        verdict = self.intake.admit(payload, key, self.t.version)
        if verdict.admitted is None or verdict.outcome == "duplicate":
            return verdict.outcome
        batch = verdict.admitted.batch
        src = verdict.source
        self.counters.received[src] += 1
        self.acks[src] = max(self.acks.get(src, -1), batch.seq)
        if verdict.outcome == "stale":
            return "stale"
        s = self.t.apply(verdict.admitted)
        if s.skipped:
            self.counters.skipped += 1
            return "skipped"
        self.t.record(s, batch.batch_size)
        self.counters.accepted += 1
        return "accepted"

    # ------------------------------------------------------------------ main loop
    def run(self, epochs: int | None = None) -> list[dict[str, Any]]:
        t = self.t
        total = t.cfg.train.epochs if epochs is None else epochs
        t.open_run()
        rows: list[dict[str, Any]] = []
        s = self.session
        token = s.liveliness().declare_token(keys.alive(self.run_id, "learner", "0"))
        subs: list[Any] = [s.declare_subscriber(keys.rollouts(self.run_id), self._on_rollout),
                s.declare_queryable(keys.weights(self.run_id), self._on_query),
                s.declare_queryable(keys.baseline(self.run_id), self._on_query),
                s.liveliness().declare_subscriber(keys.alive(self.run_id, "actor"), self._on_actor_liveliness,
                                                  history=True)]
        last_ckpt = t.version
        try:
            self.publish("policy")
            self.publish("baseline")
            fresh_epoch = True  # the epoch's clock starts with its first batch, not while actors start
            start = None
            while t.epoch < total and not self.stop.is_set():
                try:
                    key, payload = self._inbox.get(timeout=0.2)
                except queue.Empty:
                    continue
                start = start or time.perf_counter()
                if fresh_epoch:
                    t.begin_epoch()
                    fresh_epoch = False
                if self._step(key, payload) != "accepted":
                    continue
                if t.epoch_steps >= t.cfg.train.batches_per_epoch:
                    rows.append(self._end_epoch())
                    last_ckpt, fresh_epoch = t.version, True
                elif t.version - last_ckpt >= self.checkpoint_every:
                    self.checkpoint()
                    last_ckpt = t.version
            if start is not None:
                self.timing["wall_s"] = time.perf_counter() - start
        finally:
            # Whatever ended the loop (done, a signal, an error of ours): the state so far is saved.
            try:
                if t.version != last_ckpt or self.stop.is_set():
                    self.checkpoint()
            finally:
                for sub in subs:
                    sub.undeclare()
                token.undeclare()
                t.close_run()
        return rows

    def _step(self, key: str, payload: bytes) -> str:
        """One payload: judged and applied, the weights then the acknowledgements published."""
        t0 = time.perf_counter()
        outcome = self.handle(payload, key)
        t1 = time.perf_counter()
        self.timing["update_s"] += t1 - t0
        if outcome == "accepted" and self.t.version % self.publish_every == 0:
            self.publish("policy")
            self.timing["publish_s"] += time.perf_counter() - t1
        if outcome in ("accepted", "stale", "skipped"):  # after the weights: an acknowledged actor has them
            self.publish_acks()
        return outcome

    def _end_epoch(self) -> dict[str, Any]:
        """The epoch's bookkeeping; the version does not change, so actors keep sampling meanwhile."""
        t2 = time.perf_counter()
        self._snapshot()
        row = self.t.end_epoch(self._epoch_extra())
        self.timing["epoch_end_s"] += time.perf_counter() - t2
        if self.t.baseline_updated:
            self.publish("baseline")
        self.publish("policy")  # recalibrated norms; baseline_needed may change with the warm-up
        return row

    def _epoch_extra(self) -> dict[str, Any]:
        c, i = self.counters, self.intake
        base = self.t.extra_state.get("epoch_dropped_base", {})
        if not isinstance(base, dict):  # checkpoints from before rejections were counted by reason
            base = {}
        now = {"dropped": i.stale + i.duplicates + i.rejected_total + c.overflow, "rejected": i.rejected_total,
               "skipped": c.skipped}
        self.t.extra_state["epoch_dropped_base"] = now
        return {"dropped_batches": now["dropped"] - int(base.get("dropped", 0)),
                "rejected_batches": now["rejected"] - int(base.get("rejected", 0))}

    def write_stats(self, path: Path) -> None:
        data = {**self.counts(), "version": self.t.version, "epoch": self.t.epoch,
                "recomputed_baselines": self.t.recomputed_baselines, "timing": dict(self.timing),
                "seen": {k: sorted(v) for k, v in self.intake.seen.items()}}
        write_json(path, data)
