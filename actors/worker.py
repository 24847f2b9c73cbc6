"""An actor: samples episodes under the newest policy it has and rolls out the baseline policy (greedy or sampled).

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
small machine. It stops on SIGTERM, after `max_batches`, or when the learner is gone: its own
liveliness token (`alive/learner/0`) went away *and* neither a liveliness query nor an
authenticated weights query finds it within a few seconds (a peer that declares and withdraws a
token of that name stops nobody).
"""

from __future__ import annotations

import json
import logging
import threading
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import zenoh

from common.config import Config, config_from_dict
from common.errors import ConfigError
from common.model.policy import AttentionModel
from common.quantum.remote import GatewayCancelled, GatewayClient, attach_gateway
from common.rerun_log import Recorder
from common.vrp import stream_seed
from common.vrp.generate import actor_data_seed, baseline_uniforms, training_batch
from common.wire import keys
from common.wire.auth import RunAuth
from common.wire.messages import AckMessage, RolloutBatch, WeightsMessage, WireError
from common.wire.protocol import Stream, ack_key
from common.wire.signing import LearnerVerifier, strip_signature

log = logging.getLogger(__name__)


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
    learner_grace: float = 3.0  # seconds to confirm that a learner whose token went away is gone
    route_every: int = 10  # log the latest sampled route to Rerun every this many batches


class Actor:
    def __init__(self, session: zenoh.Session, opts: ActorOptions, cfg: Config | None = None,
                 gateway_for: Callable[[str], GatewayClient] | None = None, auth: RunAuth | None = None,
                 recorder: Recorder | None = None, learner_key: LearnerVerifier | None = None) -> None:
        """`learner_key`: the learner's public key; with it, weights and acks must carry the
        learner's signature (common/wire/signing.py), and an earlier learner life's are refused."""
        self.session = session
        self.auth = auth or RunAuth(None)
        self.own = self.auth.for_identity(opts.actor_id)  # what it says is sealed with its own identity key
        self.learner_key = learner_key
        self.learner_life = -1  # the newest learner life seen (0 for all without a learner key)
        self._loaded_life = {"policy": -1, "baseline": -1}
        self._pending_life: dict[str, int] = {}
        self.rejected: dict[str, int] = {}  # weights/acks payloads refused, by reason
        self._learner_gone: float | None = None  # when the learner's token went away (unconfirmed)
        self.gateway_for = gateway_for  # orientation -> client, once the model's configuration is known
        self.gateway: GatewayClient | None = None
        self.recorder = recorder or Recorder(None, f"actor-{opts.actor_id}")
        self.o = opts
        self.cfg = cfg
        self.policy: AttentionModel | None = None
        self.baseline: AttentionModel | None = None
        self.version = -1
        self.baseline_version = -1
        self.baseline_needed = False
        self.baseline_on_gateway = False  # its quantum heads estimated by a gateway (shots)
        self.acked = -1
        self.acked_version = -1  # the learner's version when it last acknowledged one of our batches
        self.sent = 0
        self.loads = 0
        self.timing = {"wait_s": 0.0, "load_s": 0.0, "rollout_s": 0.0, "send_s": 0.0}
        self.stop = threading.Event()
        self.learner_seen = False
        self._lock = threading.Lock()
        self._pending: dict[str, WeightsMessage] = {}
        self._source = ack_key(opts.actor_id, opts.incarnation)
        self._num = zlib.crc32(opts.actor_id.encode())

    # ------------------------------------------------------------------ callbacks (zenoh threads)
    def _reject(self, reason: str, detail: object) -> None:
        with self._lock:
            self._rejected_locked(reason, detail)

    def _rejected_locked(self, reason: str, detail: object) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        log.warning("ignored a %s message: %s", reason, detail)

    def _offer(self, payload: bytes, key: str) -> bool:
        """Take a weights payload received on `key` as pending if it is authentic and newer: the
        header is peeked (kind, version, life) before any tensor is decoded, so an old or replayed
        message costs no tensor decoding."""
        try:
            if key not in (keys.weights(self.o.run_id), keys.baseline(self.o.run_id)):
                raise WireError(f"weights on an unexpected key {key}")
            body, life = self._open_learners(key, payload)
            head = WeightsMessage.decode(body, load=False)
            if (head.kind == "policy") != (key == keys.weights(self.o.run_id)):
                raise WireError(f"{head.kind} weights on {key}")
            with self._lock:
                if not self._see_life_locked(life):
                    self._rejected_locked("weights", f"{head.kind} version {head.version} of an earlier learner life")
                    return False
                if not self._newer_locked(head, life):
                    if head.kind == "policy" and head.version >= self.version:
                        self.baseline_needed = head.baseline_needed
                    return True
            msg = WeightsMessage.decode(body)
        except WireError as exc:
            self._reject("weights", exc)
            return False
        except Exception as exc:  # no exception may leave a Zenoh callback
            self._reject("weights", f"{type(exc).__name__}: {exc}")
            return False
        with self._lock:
            if self._newer_locked(msg, life):  # still: another callback may have offered a newer one meanwhile
                self._pending[msg.kind] = msg
                self._pending_life[msg.kind] = life
        return True

    def _newer_locked(self, msg: WeightsMessage, life: int) -> bool:
        """Whether (life, version) of `msg` is newer than both what is loaded and what is pending."""
        cur = self._pending.get(msg.kind)
        held = (self._loaded_life[msg.kind], self.version if msg.kind == "policy" else self.baseline_version)
        new = (life, msg.version)
        return new > held and (cur is None or new > (self._pending_life[msg.kind], cur.version))

    def _on_weights(self, sample: zenoh.Sample) -> None:
        self._offer(sample.payload.to_bytes(), str(sample.key_expr))

    def _see_life_locked(self, life: int) -> bool:
        """False for a message of an earlier learner life; a newer life (a restarted learner, whose
        versions may be lower) is believed from now on and its acknowledgements counted afresh."""
        if life < self.learner_life:
            return False
        if life > self.learner_life:
            self.learner_life, self.acked_version = life, -1
        return True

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
        try:
            body, life = self._open_learners(keys.acks(self.o.run_id), sample.payload.to_bytes())
            msg = AckMessage.decode(body)
        except WireError as exc:
            self._reject("acks", exc)
            return
        except Exception as exc:
            self._reject("acks", f"{type(exc).__name__}: {exc}")
            return
        seq = msg.acks.get(self._source)
        with self._lock:
            if not self._see_life_locked(life):
                self._rejected_locked("acks", "acks of an earlier learner life")
                return
            if seq is not None:
                self.acked = max(self.acked, seq)
                self.acked_version = max(self.acked_version, msg.version)

    def _on_learner(self, sample: zenoh.Sample) -> None:
        if str(sample.key_expr) != keys.alive(self.o.run_id, "learner", "0"):
            return  # only the learner's own token counts
        if sample.kind == zenoh.SampleKind.PUT:
            self.learner_seen = True
            self._learner_gone = None
        elif self.learner_seen and self._learner_gone is None:
            log.info("the learner's token went away: checking that it is gone")
            self._learner_gone = time.monotonic()

    def _confirm_learner_gone(self) -> None:
        """Called from the main loop after the learner's token went away: stop only if no token of
        that name remains and no authenticated weights answer comes within `learner_grace` s."""
        if self._learner_gone is None:
            return
        key = keys.alive(self.o.run_id, "learner", "0")
        try:
            alive = any(r.ok is not None for r in self.session.liveliness().get(key, timeout=1.0))
        except Exception:
            alive = False
        if not alive:
            alive = self._fetch(keys.weights(self.o.run_id), timeout=self.o.learner_grace)
        if alive:
            log.info("the learner is still there: carrying on")
            self._learner_gone = None
        else:
            log.info("the learner left: stopping")
            self.stop.set()

    # ------------------------------------------------------------------ weights
    def _fetch(self, key: str, timeout: float = 2.0) -> bool:
        """Query `key`; True when an authentic weights payload came back."""
        got = False
        for reply in self.session.get(key, payload=self.own.query_token(key), timeout=timeout):
            if reply.ok is not None:
                got |= self._offer(reply.ok.payload.to_bytes(), str(reply.ok.key_expr))
        return got

    def _model(self, msg: WeightsMessage) -> AttentionModel:
        if self.cfg is None:
            if msg.config is None:
                raise ConfigError("the learner's weights carry no configuration; start the actor with --preset")
            self.cfg = config_from_dict(msg.config)
        if self.cfg.model_hash() != msg.config_hash:
            raise ConfigError(f"model mismatch: this actor's config hash {self.cfg.model_hash()} != the learner's "
                              f"{msg.config_hash} (start the actor with the learner's preset and overrides)")
        learned = msg.config.get("train", {}).get("precision") if isinstance(msg.config, dict) else None
        if learned in ("fp32", "bf16"):  # the learner's resolved precision: its baseline check replays ours
            self.cfg.train.precision = learned
        return AttentionModel(self.cfg)

    def _gateway(self) -> GatewayClient | None:
        """The QPU gateway client for the model's orientation (made once the configuration is known)."""
        if self.gateway is None and self.gateway_for is not None and self.cfg is not None:
            self.gateway = self.gateway_for(self.cfg.model.orientation)
            self.gateway.cancel = self.stop  # a stop ends the batch in flight at the gateway
            if self.recorder.enabled:
                path = f"actors/{self.o.actor_id}/gateway"

                def show(done: int, total: int, seconds: float) -> None:  # the batch in flight, in Rerun
                    self.recorder.scalars(path, {"answered_share": done / max(1, total), "jobs_answered": done,
                                                 "seconds": seconds}, None)
                    if done >= total:  # one point per batch: its wait for the gateway (the live view plots it)
                        self.recorder.scalars(path, {"batch_seconds": seconds}, None)

                self.gateway.on_progress = show
        return self.gateway

    def _fits(self, msg: WeightsMessage, model: AttentionModel) -> str | None:
        """None when `msg` may be loaded into `model`; else why not."""
        assert self.cfg is not None
        if msg.config_hash != self.cfg.model_hash():
            return f"model hash {msg.config_hash}, this actor's model is {self.cfg.model_hash()}"
        own = model.state_dict()
        if set(own) != set(msg.state):
            return f"tensor names differ ({len(set(own) ^ set(msg.state))} not in both)"
        for name, t in msg.state.items():
            mine = own[name]
            if t.shape != mine.shape or t.dtype != mine.dtype:
                return f"{name}: {t.dtype}{list(t.shape)}, expected {mine.dtype}{list(mine.shape)}"
            if t.is_floating_point() and not bool(torch.isfinite(t).all()):
                return f"{name} has non-finite values"
        return None

    def apply_pending(self) -> bool:
        """Load any newer weights received (each checked against the model); True when the policy changed."""
        with self._lock:
            pending, self._pending = self._pending, {}
            lives, self._pending_life = self._pending_life, {}
        changed = False
        for kind in ("policy", "baseline"):
            msg = pending.get(kind)
            if msg is None:
                continue
            if kind == "policy":
                if self.policy is None:
                    self.policy = self._model(msg)
                    attach_gateway(self.policy, self._gateway())
                problem = self._fits(msg, self.policy)
                if problem is not None:
                    self._reject("weights", f"policy version {msg.version} not loaded: {problem}")
                    continue
                self.policy.load_state_dict(msg.state)
                self.version = msg.version
                self._loaded_life[kind] = lives.get(kind, 0)
                self.baseline_needed = msg.baseline_needed
                changed = True
                self.loads += 1
            else:
                if self.baseline is None:
                    self.baseline = self._model(msg).eval()
                    self.baseline_on_gateway = attach_gateway(self.baseline, self._gateway()) > 0
                problem = self._fits(msg, self.baseline)
                if problem is not None:
                    self._reject("weights", f"baseline version {msg.version} not loaded: {problem}")
                    continue
                self.baseline.load_state_dict(msg.state)
                self.baseline_version = msg.version
                self._loaded_life[kind] = lives.get(kind, 0)
        return changed

    # ------------------------------------------------------------------ one batch
    @torch.no_grad()
    def rollout(self, seq: int, sampler: torch.Generator) -> RolloutBatch:
        assert self.policy is not None and self.cfg is not None
        seed = actor_data_seed(self.cfg.train.seed, self.o.actor_id, self.o.incarnation, seq)
        inst = training_batch(self.cfg, seed)
        self.policy.train()  # the learner recomputes log-likelihoods in train mode on the same batch
        roll = self.policy.decode(inst, "sample", sampler)
        bl, bl_version = None, None
        if self.baseline_needed and self.baseline is not None and not self.baseline_on_gateway:
            # the baseline policy's episodes as the learner makes them: greedy, or sampled (the
            # paper) from the batch's own numbers, so the learner can check them in one pass. A
            # gateway's heads are estimates the learner cannot check: then it rolls out itself.
            mode = self.cfg.train.baseline_decode
            bl = self.baseline.decode(inst, mode, uniforms=None if mode == "greedy" else
                                      baseline_uniforms(seed, inst))
            bl_version = self.baseline_version
        return RolloutBatch(self.o.actor_id, self.o.incarnation, seq, self.version, bl_version, inst, roll.actions,
                            roll.cost, roll.log_likelihood, None if bl is None else bl.cost, seed,
                            None if bl is None else bl.actions)

    # ------------------------------------------------------------------ main loop
    def run(self) -> int:
        o, s = self.o, self.session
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
            self.apply_pending()
            log.info("actor %s (incarnation %d) joined at policy version %d", o.actor_id, o.incarnation, self.version)
            sample_seed = stream_seed(self.cfg.train.seed if self.cfg else 0, Stream.ACTOR_SAMPLE, self._num,
                                      o.incarnation)
            sampler = torch.Generator().manual_seed(sample_seed)
            seq = 0
            while not self.stop.is_set() and (o.max_batches is None or seq < o.max_batches):
                self._confirm_learner_gone()
                if self.stop.is_set():
                    break
                t0 = time.perf_counter()
                if not self._wait_credit(seq):  # first: the acknowledgement follows the newer weights
                    break
                t1 = time.perf_counter()
                if seq % o.weights_every == 0:
                    self.apply_pending()
                t2 = time.perf_counter()
                try:
                    batch = self.rollout(seq, sampler)
                except GatewayCancelled:
                    log.info("stopping: batch %d abandoned at the gateway", seq)
                    break
                t3 = time.perf_counter()
                pub.put(self.own.seal(rollout_key, batch.encode()))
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
                 self.loads, self.version)
        return 0

    def _join(self) -> bool:
        end = time.monotonic() + self.o.join_timeout
        while time.monotonic() < end and not self.stop.is_set():
            self._fetch(keys.weights(self.o.run_id))
            with self._lock:
                have = "policy" in self._pending
            if have:
                self._fetch(keys.baseline(self.o.run_id))
                return True
            time.sleep(0.2)
        return False

    def _wait_credit(self, seq: int) -> bool:
        """Block while `max_inflight` batches are unacknowledged (at most `ack_timeout` s)."""
        end = time.monotonic() + self.o.ack_timeout
        while seq - self.acked - 1 >= self.o.max_inflight:
            if self._learner_gone is not None:
                self._confirm_learner_gone()
            if self.stop.is_set():
                return False
            if time.monotonic() > end:
                log.info("no acknowledgement for %.0f s: sending anyway", self.o.ack_timeout)
                break
            time.sleep(0.002)
        # The weights of the acknowledging version were published before the ack, but a large
        # payload can be delivered a moment after a small one: wait for them (bounded).
        end = time.monotonic() + 1.0
        while time.monotonic() < end and not self.stop.is_set():
            with self._lock:
                newest = max(self.version, self._pending["policy"].version if "policy" in self._pending else -1)
                if newest >= self.acked_version:
                    break
            time.sleep(0.001)
        return True

    def stats(self) -> dict[str, Any]:
        return {"actor": self.o.actor_id, "incarnation": self.o.incarnation, "sent": self.sent,
                "loads": self.loads, "version": self.version, "timing": self.timing, "rejected": dict(self.rejected)}

    def write_stats(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text(json.dumps(self.stats()))
        tmp.replace(path)
