"""The distributed learner: rollout batches in over Zenoh, versioned weights out.

The learner owns a :class:`~learner.trainer.Trainer` (the same policy, update, baseline, epoch
bookkeeping and checkpoints as serial mode) and feeds it the actors' batches:

- each (actor, incarnation, sequence number) is accepted at most once (duplicates counted);
- a batch whose policy version lags the learner's by more than `max_policy_lag` is dropped and
  counted; the rest are weighted by the truncated importance ratio `min(1, p_theta / p_theta_v)`
  of the routes' log-likelihood recomputed under the current weights;
- garbled payloads are logged and counted, never fatal;
- after each update the weights are published (every `publish_every` versions), then the
  acknowledgements (on their own small key) that actors use for flow control; the latest
  weights also answer queries on the weights key, so a late-joining actor gets them at once;
- an epoch is `batches_per_epoch` accepted updates; at its end the baseline rule runs as in
  serial mode and, when the baseline changes, its weights are published on the baseline key;
- checkpoints every `checkpoint_every` versions, at every epoch end and on shutdown.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from common.wire import keys
from common.wire.messages import AckMessage, RolloutBatch, WeightsMessage, WireError
from learner.trainer import Trainer

log = logging.getLogger(__name__)


@dataclass
class Counters:
    received: dict[str, int] = field(default_factory=lambda: defaultdict(int))  # per source, unique batches
    accepted: int = 0
    stale: int = 0
    duplicates: int = 0
    garbled: int = 0
    overflow: int = 0

    def to_dict(self) -> dict[str, Any]:
        return {"received": dict(self.received), "accepted": self.accepted, "dropped_stale": self.stale,
                "duplicates": self.duplicates, "garbled": self.garbled, "overflow": self.overflow}


def source_key(actor: str, incarnation: int) -> str:
    return f"{actor}:{incarnation}"


class DistributedLearner:
    def __init__(self, trainer: Trainer, session: zenoh.Session, run_id: str, publish_every: int = 1,
                 checkpoint_every: int = 100, queue_size: int = 256) -> None:
        self.t = trainer
        self.session = session
        self.run_id = run_id
        self.publish_every = max(1, publish_every)
        self.checkpoint_every = max(1, checkpoint_every)
        self.max_lag = trainer.cfg.train.max_policy_lag
        self.counters = Counters()
        self.seen: dict[str, set[int]] = defaultdict(set)
        self.acks: dict[str, int] = {}
        self.actors_alive: set[str] = set()
        self.stop = threading.Event()
        self._inbox: queue.Queue[bytes] = queue.Queue(maxsize=queue_size)
        self._lock = threading.Lock()
        self._latest: dict[str, bytes] = {}
        self.timing: dict[str, float] = defaultdict(float)  # update_s, publish_s, epoch_end_s, wall_s
        self._restore(trainer.extra_state.get("learner", {}))

    # ------------------------------------------------------------------ state in checkpoints
    def _restore(self, state: dict[str, Any]) -> None:
        self.acks = {str(k): int(v) for k, v in state.get("acks", {}).items()}
        for k, v in state.get("received", {}).items():
            self.counters.received[str(k)] = int(v)
        for name in ("accepted", "stale", "duplicates", "garbled", "overflow"):
            setattr(self.counters, name, int(state.get(name, 0)))

    def _snapshot(self) -> None:
        c = self.counters
        self.t.extra_state["learner"] = {"acks": dict(self.acks), "received": dict(c.received), "accepted": c.accepted,
                                         "stale": c.stale, "duplicates": c.duplicates, "garbled": c.garbled,
                                         "overflow": c.overflow}

    def checkpoint(self) -> Path:
        self._snapshot()
        return self.t.save()

    # ------------------------------------------------------------------ zenoh callbacks (other threads)
    def _on_rollout(self, sample: zenoh.Sample) -> None:
        try:
            self._inbox.put_nowait(sample.payload.to_bytes())
        except queue.Full:
            with self._lock:
                self.counters.overflow += 1

    def _on_query(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        kind = "baseline" if key.endswith("/baseline") else "policy"
        with self._lock:
            payload = self._latest.get(kind)
        if payload is not None:
            query.reply(key, payload)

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
        if kind == "baseline" and self.t.baseline.frozen_policy() is None:
            return
        payload = self._weights_message(kind).encode()
        with self._lock:
            self._latest[kind] = payload
        self.session.put(keys.weights(self.run_id) if kind == "policy" else keys.baseline(self.run_id), payload)

    # ------------------------------------------------------------------ one batch
    def handle(self, payload: bytes) -> str:
        """Decode and apply one payload; returns what happened (accepted, stale, duplicate, garbled)."""
        try:
            batch = RolloutBatch.decode(payload)
            self._check_shapes(batch)
        except WireError as exc:
            self.counters.garbled += 1
            log.warning("dropped a garbled rollout payload (%d bytes): %s", len(payload), exc)
            return "garbled"
        src = source_key(*batch.source)
        if batch.seq in self.seen[src]:
            self.counters.duplicates += 1
            return "duplicate"
        self.seen[src].add(batch.seq)
        self.counters.received[src] += 1
        self.acks[src] = max(self.acks.get(src, -1), batch.seq)
        lag = self.t.version - batch.policy_version
        if lag > self.max_lag or lag < 0:
            self.counters.stale += 1
            return "stale"
        s = self.t.apply(batch)
        self.t.record(s, batch.batch_size)
        self.counters.accepted += 1
        return "accepted"

    def _check_shapes(self, batch: RolloutBatch) -> None:
        p = self.t.cfg.problem
        if batch.inst.num_nodes != p.num_customers + 1 or batch.inst.split != p.split:
            raise WireError(f"rollout from {batch.actor}: {batch.inst.num_nodes} nodes, split={batch.inst.split}; "
                            f"this run trains {p.num_customers + 1} nodes, split={p.split}")

    # ------------------------------------------------------------------ main loop
    def run(self, epochs: int | None = None) -> list[dict[str, Any]]:
        t = self.t
        total = t.cfg.train.epochs if epochs is None else epochs
        t.write_config()
        rows: list[dict[str, Any]] = []
        s = self.session
        token = s.liveliness().declare_token(keys.alive(self.run_id, "learner", "0"))
        subs = [s.declare_subscriber(keys.rollouts(self.run_id), self._on_rollout),
                s.declare_queryable(keys.weights(self.run_id), self._on_query),
                s.declare_queryable(keys.baseline(self.run_id), self._on_query),
                s.liveliness().declare_subscriber(keys.alive(self.run_id, "actor"), self._on_actor_liveliness,
                                                  history=True)]
        try:
            self.publish("policy")
            self.publish("baseline")
            fresh_epoch = True  # the epoch's clock starts with its first batch, not while actors start
            start = None
            last_ckpt = t.version
            while t.epoch < total and not self.stop.is_set():
                try:
                    payload = self._inbox.get(timeout=0.2)
                except queue.Empty:
                    continue
                start = start or time.perf_counter()
                if fresh_epoch:
                    t.begin_epoch()
                    fresh_epoch = False
                t0 = time.perf_counter()
                outcome = self.handle(payload)
                t1 = time.perf_counter()
                self.timing["update_s"] += t1 - t0
                if outcome == "accepted" and t.version % self.publish_every == 0:
                    self.publish("policy")
                    self.timing["publish_s"] += time.perf_counter() - t1
                if outcome in ("accepted", "stale"):  # after the weights: an acknowledged actor has them
                    self.session.put(keys.acks(self.run_id), AckMessage(t.version, dict(self.acks)).encode())
                if outcome != "accepted":
                    continue
                if t.epoch_steps >= t.cfg.train.batches_per_epoch:
                    # The version does not change here: actors keep sampling while the epoch ends.
                    t2 = time.perf_counter()
                    self._snapshot()
                    rows.append(t.end_epoch(self._epoch_extra()))
                    self.timing["epoch_end_s"] += time.perf_counter() - t2
                    last_ckpt = t.version
                    if t.baseline_updated:
                        self.publish("baseline")
                    self.publish("policy")  # recalibrated norms; baseline_needed may change with the warm-up
                    fresh_epoch = True
                elif t.version - last_ckpt >= self.checkpoint_every:
                    self.checkpoint()
                    last_ckpt = t.version
            if start is not None:
                self.timing["wall_s"] = time.perf_counter() - start
            if t.version != last_ckpt or self.stop.is_set():
                self.checkpoint()
        finally:
            for sub in subs:
                sub.undeclare()
            token.undeclare()
        return rows

    def _epoch_extra(self) -> dict[str, Any]:
        c = self.counters
        prev = self.t.extra_state.get("epoch_dropped_base", 0)
        dropped = c.stale + c.duplicates + c.garbled + c.overflow
        self.t.extra_state["epoch_dropped_base"] = dropped
        return {"dropped_batches": dropped - prev}

    def write_stats(self, path: Path) -> None:
        data = {**self.counters.to_dict(), "version": self.t.version, "epoch": self.t.epoch,
                "recomputed_baselines": self.t.recomputed_baselines, "timing": dict(self.timing),
                "seen": {k: sorted(v) for k, v in self.seen.items()}}
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(data, indent=1))
        tmp.replace(path)
