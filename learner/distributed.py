"""The distributed learner's rollout source: the actors' batches in over Zenoh, versioned weights out.

:class:`ZenohSource` is the rollout source (learner/sources.py) of a distributed run; the loop,
the update, the epoch bookkeeping and the checkpoints are the trainer's, the same as in serial
mode (learner/trainer.py `Trainer.run`):

- a payload is screened in the Zenoh callback (size before any copy, then the run tag) and
  queued on its actor id's own queue, at most `credit` deep (more are refused, `over_credit`);
  the loop serves the actor ids in turn, so one actor cannot crowd out the rest;
- every payload goes through the source's :class:`~learner.intake.Intake` (authentication,
  decoding, the routes replayed through the env, costs recomputed, the actor id bound to the key,
  (actor, incarnation, sequence number) handled at most once, staleness); a rejected payload is
  one log line and a counter by reason, never an exception;
- a batch whose policy version lags the learner's by more than `max_policy_lag` is dropped and
  counted; the rest are weighted by the truncated importance ratio `min(1, p_theta / p_theta_v)`,
  both log-likelihoods computed by the learner: under the current weights (the update) and under
  the weights it published as version v (:class:`PublishedPolicies`, one teacher-forced pass
  without gradients per lagged batch); an actor's claimed log-likelihood is never used;
- after each update the weights are published (every `publish_every` versions) -- never when
  they are not finite -- then the acknowledgements (on their own small key) that actors use for
  flow control; the latest weights also answer queries on the weights key, so a late-joining
  actor gets them at once; every payload is sealed with the run secret (common/wire/auth.py);
- at an epoch's end, when the baseline changed, its weights are published on the baseline key,
  then the policy's (recalibrated norms).
"""

from __future__ import annotations

import copy
import logging
import threading
import time
from collections import defaultdict, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import zenoh
from torch import Tensor

from common.config import Config
from common.model.policy import AttentionModel
from common.vrp.env import Instances, Trajectory
from common.wire import keys
from common.wire.auth import RunAuth
from common.wire.messages import AckMessage, WeightsMessage, WireError
from common.wire.signing import LearnerSigner
from learner.core import AdmittedBatch, LearnerCore, StepStats
from learner.intake import Intake
from learner.runfiles import write_json
from learner.trainer import Trainer

log = logging.getLogger(__name__)


MAX_RECEIVED_SOURCES = 65536
"""Sources (actor:incarnation) whose admitted batches are counted one by one; beyond, the least
recently counted are folded into `IntakeCounters.received_earlier` (a flood of incarnations)."""


@dataclass
class IntakeCounters:
    received: dict[str, int] = field(default_factory=dict)  # per source, admitted batches (most recent last)
    received_earlier: int = 0  # admitted batches of the sources folded out of `received`
    accepted: int = 0
    skipped: int = 0  # admitted, but the update was skipped (non-finite loss or gradient)
    overflow: int = 0
    unauthenticated_queries: int = 0

    def count_received(self, source: str) -> None:
        self.received[source] = self.received.pop(source, 0) + 1  # to the end: the most recent
        while len(self.received) > MAX_RECEIVED_SOURCES:
            self.received_earlier += self.received.pop(next(iter(self.received)))


MAX_ALIVE = 4096
"""Actor ids whose liveliness tokens the learner tracks at once (for its log lines); a token beyond
is counted in `AliveActors.untracked`, not kept (a flood of tokens from a holder of the secret)."""


@dataclass
class AliveActors:
    ids: set[str] = field(default_factory=set)
    untracked: int = 0  # tokens that came while MAX_ALIVE ids were tracked

    def joined(self, actor: str) -> bool:
        """Track `actor`; False (counted) when MAX_ALIVE others are tracked already."""
        if actor not in self.ids and len(self.ids) >= MAX_ALIVE:
            self.untracked += 1
            return False
        self.ids.add(actor)
        return True

    def left(self, actor: str) -> None:
        self.ids.discard(actor)

    def __len__(self) -> int:
        return len(self.ids)


CREDIT = 4
"""Batches each actor id may have waiting at the learner (an actor keeps `max_inflight`, default 1,
unacknowledged): more are refused as `over_credit`."""
MAX_SOURCES = 1024  # actor ids with batches waiting at once (more: counted as overflow)

ACK_WINDOW = 1024
"""Acknowledgements name the most recently acknowledged (actor, incarnation) pairs, at most this
many (below the actors' MAX_ACKS): their size is bounded by the actors alive, not by the run's history."""


def note_ack(acks: dict[str, int], source: str, seq: int, window: int = ACK_WINDOW) -> None:
    """Record that `source`'s batch `seq` was handled: the entry moves to the newest end (dicts keep
    insertion order), the oldest beyond `window` are dropped (incarnations that stopped sending)."""
    acks[source] = max(acks.pop(source, -1), seq)
    while len(acks) > window:
        del acks[next(iter(acks))]


class PublishedPolicies:
    """The policy weights the learner published lately, by version, and the log-likelihood of
    routes under any of them: the behaviour policy of a lagged batch, recomputed instead of believed.

    Actors sample in train mode (batch statistics), so a version's parameters and buffers as
    published define its routes' probabilities; a republication under the same version (the epoch
    end's, recalibrated norms) replaces the entry. Versions older than `max_lag` behind the newest
    are dropped: a batch that old is stale anyway. After a restart the history starts empty, and a
    lagged batch of a version not published by this learner life has no behaviour policy here
    (`log_likelihood` returns None; the source drops it as stale)."""

    def __init__(self, max_lag: int, skip_first: bool = False) -> None:
        """`skip_first`: the routes' first step is forced (multi-start training), not counted."""
        self.max_lag, self.skip_first = max_lag, skip_first
        self._states: dict[int, dict[str, Tensor]] = {}
        self._scratch: AttentionModel | None = None
        self.recomputed = 0
        self.time_s = 0.0

    def record(self, version: int, policy: AttentionModel) -> None:
        self._states[version] = {k: v.detach().clone() for k, v in policy.state_dict().items()}
        for v in [v for v in self._states if v < version - self.max_lag]:
            del self._states[v]
        if self._scratch is None:
            self._scratch = copy.deepcopy(policy)

    def versions(self) -> list[int]:
        return sorted(self._states)

    @torch.no_grad()
    def log_likelihood(self, version: int, inst: Instances, actions: Tensor, traj: Trajectory) -> Tensor | None:
        """[B] the routes' log-likelihood under the weights published as `version` (teacher
        forcing, train mode as the actors sample), or None when this learner did not publish it
        lately."""
        state = self._states.get(version)
        if state is None or self._scratch is None:
            return None
        t0 = time.perf_counter()
        model = self._scratch
        model.load_state_dict(state)
        model.train()
        dev = next(model.parameters()).device
        ll = model.evaluate(inst.to(dev), actions.to(dev), traj=traj.to(dev), skip_first=self.skip_first)
        self.recomputed += 1
        self.time_s += time.perf_counter() - t0
        return ll


@dataclass(frozen=True)
class SourceOptions:
    """`publish_every`: the weights go out every this many versions; `credit`: the batches each
    actor id may have waiting (more are refused, `over_credit`); `signer`: the learner's private
    key, with which weights and acks carry its signature (common/wire/signing.py), which actors
    holding the public key require."""

    publish_every: int = 1
    credit: int = CREDIT
    signer: LearnerSigner | None = None


class ZenohSource:
    """Rollout batches from the actors of run `run_id` on `session`; weights and acks published.

    `refuse_nonfinite(what)` is called when the weights to publish are not finite (the trainer's:
    it restores the newest intact checkpoint's, which are published instead)."""

    def __init__(self, cfg: Config, session: zenoh.Session, run_id: str, auth: RunAuth,
                 refuse_nonfinite: Callable[[str], None], opts: SourceOptions = SourceOptions()) -> None:
        self.cfg = cfg
        self.signer = opts.signer
        self.session = session
        self.run_id = run_id
        self.auth = auth
        self.refuse_nonfinite = refuse_nonfinite
        self.intake = Intake(cfg, auth, max_lag=cfg.train.max_policy_lag)
        self.published = PublishedPolicies(cfg.train.max_policy_lag, cfg.multistart)
        self.publish_every = max(1, opts.publish_every)
        self.counters = IntakeCounters()
        self.acks: dict[str, int] = {}
        self.actors_alive = AliveActors()
        self.stop = threading.Event()
        self.timing: dict[str, float] = defaultdict(float)  # update_s, publish_s, epoch_end_s, wall_s
        self.credit = max(1, opts.credit)
        self._lock = threading.Lock()
        self._waiting = threading.Condition(threading.Lock())  # guards _queues and _turns
        self._queues: dict[str, deque[tuple[str, bytes]]] = {}  # per actor id: (key, body), oldest first
        self._turns: deque[str] = deque()  # actor ids with a batch waiting, in serving order
        self._latest: dict[str, bytes] = {}
        self._epoch_base: dict[str, int] = {}  # the drop counters at the start of the epoch
        self._core: LearnerCore | None = None
        self._subs: list[Any] = []
        self._token: Any = None
        self._start: float | None = None
        self._epoch_end_t0: float | None = None

    @property
    def core(self) -> LearnerCore:
        assert self._core is not None, "open() first"
        return self._core

    # ------------------------------------------------------------------ the source's life
    def open(self, core: LearnerCore) -> None:
        """Listen (rollouts, weights queries, actors' liveliness), announce the learner, publish."""
        self._core = core
        self.intake.baseline = core.baseline_ref
        s = self.session
        self._token = s.liveliness().declare_token(keys.alive(self.run_id, "learner", "0"))
        self._subs = [s.declare_subscriber(keys.rollouts(self.run_id), self._on_rollout),
                      s.declare_queryable(keys.weights(self.run_id), self._on_query),
                      s.declare_queryable(keys.baseline(self.run_id), self._on_query),
                      s.declare_queryable(keys.acks(self.run_id), self._on_query),
                      s.liveliness().declare_subscriber(keys.alive(self.run_id, "actor"), self._on_actor_liveliness,
                                                        history=True)]
        self.publish("policy")
        self.publish("baseline")

    def stopped(self) -> bool:
        return self.stop.is_set()

    def close(self) -> None:
        """The learner's last word to its actors (acks marked final: they stop, where a learner
        out of reach leaves them waiting for it), then its subscriptions and token withdrawn."""
        if self._start is not None:
            self.timing["wall_s"] = time.perf_counter() - self._start
        if self._subs and self._core is not None:
            try:
                self.publish_acks(final=True)
            except Exception as exc:  # a closing session: the actors time out instead
                log.warning("the final acknowledgement was not sent: %s", exc)
        for sub in self._subs:
            sub.undeclare()
        if self._token is not None:
            self._token.undeclare()
        self._subs, self._token = [], None

    # ------------------------------------------------------------------ one batch
    def next(self) -> AdmittedBatch | None:
        """The next payload judged by the intake; an admitted, fresh batch is returned."""
        item = self._take(0.2)
        if item is None:
            return None
        key, body = item
        t0 = time.perf_counter()
        self._start = self._start or t0
        r = self.admit(body, key, t0)
        if r is None:
            self.timing["update_s"] += time.perf_counter() - t0
        return r

    def _take(self, timeout: float) -> tuple[str, bytes] | None:
        """The next waiting batch, actor ids served in turn (one batch each per round)."""
        with self._waiting:
            if not self._turns:
                self._waiting.wait(timeout)
            if not self._turns:
                return None
            actor = self._turns.popleft()
            q = self._queues[actor]
            item = q.popleft()
            if q:
                self._turns.append(actor)
            else:
                del self._queues[actor]
            return item

    def admit(self, body: bytes, key: str, t0: float) -> AdmittedBatch | None:
        """Judge one screened payload received on `key`: None unless it is admitted and fresh (a
        stale batch is acknowledged, so its actor moves on)."""
        verdict = self.intake.admit_body(body, key, self.core.version)
        if verdict.admitted is None or verdict.outcome == "duplicate":
            return None
        batch = verdict.admitted.batch
        self.counters.count_received(verdict.source)
        note_ack(self.acks, verdict.source, batch.seq)
        behaviour = None
        if verdict.outcome == "accepted" and batch.policy_version != self.core.version:
            try:
                behaviour = self.published.log_likelihood(batch.policy_version, batch.inst, batch.actions,
                                                          verdict.admitted.traj)
            except Exception as exc:  # a bug of ours must not stop the learner: the batch is refused
                self.intake.count("internal")
                log.exception("rejected a rollout batch of %s: internal error %s", verdict.source, type(exc).__name__)
                self.publish_acks()
                return None
            if behaviour is None:  # a version this learner life did not publish (a restart): no weights to weigh by
                self.intake.count_stale()
                verdict.outcome = "stale"
        if verdict.outcome == "stale":
            self.publish_acks()
            return None
        return AdmittedBatch(verdict.admitted, t0, behaviour_ll=behaviour)

    def after_step(self, r: AdmittedBatch, s: StepStats) -> None:
        """Counted; the weights (every `publish_every` versions), then the acknowledgements, out."""
        t1 = time.perf_counter()
        self.timing["update_s"] += t1 - r.started
        if s.skipped:
            self.counters.skipped += 1
        else:
            self.counters.accepted += 1
            if self.core.version % self.publish_every == 0:
                self.publish("policy")
                self.timing["publish_s"] += time.perf_counter() - t1
        self.publish_acks()  # after the weights: an acknowledged actor has them
        self._epoch_end_t0 = time.perf_counter()

    def after_epoch(self) -> None:
        """The baseline's weights when it changed, then the policy's (recalibrated norms;
        baseline_needed may change with the warm-up)."""
        if self._epoch_end_t0 is not None:
            self.timing["epoch_end_s"] += time.perf_counter() - self._epoch_end_t0
        if self.core.baseline_updated:
            self.publish("baseline")
        self.publish("policy")

    def epoch_extra(self) -> dict[str, Any]:
        c, i = self.counters, self.intake
        base = self._epoch_base
        now = {"dropped": i.stale + i.duplicates + i.rejected_total + c.overflow, "rejected": i.rejected_total}
        self._epoch_base = now
        return {"dropped_batches": now["dropped"] - int(base.get("dropped", 0)),
                "rejected_batches": now["rejected"] - int(base.get("rejected", 0))}

    # ------------------------------------------------------------------ state in checkpoints
    def state_dict(self) -> dict[str, Any]:
        c, i = self.counters, self.intake
        return {"acks": dict(self.acks), "received": dict(c.received), "received_earlier": c.received_earlier,
                "accepted": c.accepted, "skipped": c.skipped,
                "overflow": c.overflow, "stale": i.stale, "duplicates": i.duplicates,
                "rejected": i.to_dict()["rejected"],
                "epoch_base": dict(self._epoch_base), "seen": i.seen.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.acks = {}
        for k, v in state.get("acks", {}).items():  # in their order: oldest first
            note_ack(self.acks, str(k), int(v))
        for k, v in state.get("received", {}).items():
            self.counters.received[str(k)] = int(v)
        self.counters.received_earlier = int(state.get("received_earlier", 0))
        for name in ("accepted", "skipped", "overflow"):
            setattr(self.counters, name, int(state.get(name, 0)))
        self.intake.seen.load_state_dict(state.get("seen", []))  # checkpoints before it: none remembered
        base = state.get("epoch_base", {})
        # checkpoints from before rejections were counted by reason kept a number here
        self._epoch_base = {str(k): int(v) for k, v in base.items()} if isinstance(base, dict) else {}
        self.intake.restore(state)

    def counts(self) -> dict[str, Any]:
        c = self.counters
        return {"received": dict(c.received), "received_earlier": c.received_earlier, "accepted": c.accepted,
                "skipped_steps": c.skipped,
                "overflow": c.overflow, "unauthenticated_queries": c.unauthenticated_queries,
                "recomputed_likelihoods": self.published.recomputed, "likelihood_s": self.published.time_s,
                **self.intake.to_dict()}

    # ------------------------------------------------------------------ zenoh callbacks (other threads)
    def _on_rollout(self, sample: zenoh.Sample) -> None:
        """Cheap rejection first: the size (before a copy) and the run tag (`Intake.screen`), then
        the actor's own queue, at most `credit` deep; only then the main loop's full intake."""
        try:
            key = str(sample.key_expr)
            body = self.intake.screen(key, sample.payload)
            if body is None:
                return
            actor = keys.last_chunk(key)
            with self._waiting:
                q = self._queues.get(actor)
                if q is None and len(self._queues) >= MAX_SOURCES:
                    self.counters.overflow += 1
                    return
                refused = q is not None and len(q) >= self.credit
                if not refused:
                    if q is None:
                        q = self._queues[actor] = deque()
                        self._turns.append(actor)
                    q.append((key, body))
                    self._waiting.notify()
            if refused:  # outside the queues' lock
                self.intake.refuse(key, "over_credit", f"{self.credit} of {actor}'s batches waiting already")
        except Exception:  # no exception may leave a Zenoh callback
            log.exception("rollout callback failed")

    def _on_query(self, query: zenoh.Query) -> None:
        """The latest weights (and with them the run's configuration), or the latest acks (an
        actor whose ack was lost in a partition asks), to authenticated queries only
        (`RunAuth.query_token`); others get no reply and are counted."""
        try:
            key = str(query.key_expr)
            kind = "baseline" if key.endswith("/baseline") else "acks" if key.endswith("/acks") else "policy"
            asked = {"policy": keys.weights, "baseline": keys.baseline, "acks": keys.acks}[kind](self.run_id)
            try:
                self.auth.check_query(asked, None if query.payload is None else query.payload.to_bytes())
            except WireError as exc:
                with self._lock:
                    self.counters.unauthenticated_queries += 1
                log.warning("ignored a %s query on %s: %s", kind, key, exc)
                return
            with self._lock:
                payload = self._latest.get(kind)
            if payload is not None:
                query.reply(asked, payload)
        except Exception:
            log.exception("weights query failed")

    def _on_actor_liveliness(self, sample: zenoh.Sample) -> None:
        try:
            actor = keys.last_chunk(str(sample.key_expr))
            if sample.kind == zenoh.SampleKind.PUT:
                if self.actors_alive.joined(actor):
                    log.info("actor %s joined (%d alive)", actor, len(self.actors_alive))
                elif self.actors_alive.untracked == 1:
                    log.warning("actor %s joined beyond the %d tracked: not tracked (nor any more beyond)", actor,
                                MAX_ALIVE)
            else:
                self.actors_alive.left(actor)
                log.info("actor %s left (%d alive)", actor, len(self.actors_alive))
        except Exception:
            log.exception("liveliness callback failed")

    # ------------------------------------------------------------------ publishing
    def _weights_message(self, kind: str) -> WeightsMessage:
        core = self.core
        module = core.policy if kind == "policy" else core.baseline.frozen_policy()
        assert module is not None
        return WeightsMessage(kind, core.version if kind == "policy" else core.baseline.updates, self.cfg.model_hash(),
                              core.baseline.updates, dict(module.state_dict()), core.baseline.needs_rollout,
                              self.cfg.to_dict())

    def publish(self, kind: str = "policy") -> None:
        """Publish the policy (or baseline) weights, sealed; non-finite weights are refused (the
        trainer restores its newest intact checkpoint's) and the restored ones go out instead."""
        if kind == "baseline" and self.core.baseline.frozen_policy() is None:
            return
        if not self.core.weights_finite():
            self.refuse_nonfinite("publication")
        key = keys.weights(self.run_id) if kind == "policy" else keys.baseline(self.run_id)
        payload = self._seal(key, self._weights_message(kind).encode())
        if kind == "policy":
            self.published.record(self.core.version, self.core.policy)
        with self._lock:
            self._latest[kind] = payload
        self.session.put(key, payload)

    def publish_acks(self, final: bool = False) -> None:
        key = keys.acks(self.run_id)
        payload = self._seal(key, AckMessage(self.core.version, dict(self.acks), final).encode())
        with self._lock:
            self._latest["acks"] = payload  # for an actor that asks (its ack lost in a partition)
        self.session.put(key, payload)

    def _seal(self, key: str, body: bytes) -> bytes:
        """What only the learner says: signed by its key when it has one, then sealed with the run tag."""
        return self.auth.seal(key, self.signer.sign(key, body) if self.signer is not None else body)


def write_stats(path: Path, trainer: Trainer, source: ZenohSource) -> None:
    """learner_stats.json: the source's counters, the trainer's numeric guards and timings."""
    core = trainer.core
    write_json(path, {**source.counts(), "numeric": dict(core.numeric), "write_failures": trainer.log.write_failures,
                      "version": core.version, "epoch": core.epoch, "recomputed_baselines": core.recomputed_baselines,
                      "timing": dict(source.timing), "seen": source.intake.seen.sources()})
