"""An actor's core, without transport: its policy and baseline, the weights waiting to be loaded,
and one batch's sampling (actors/worker.py is the Zenoh shell around it).

Weights are offered as authenticated bodies with the learner life they came from; a version is
taken only when (life, version) is newer than both what is loaded and what is waiting, and loaded
only when its model hash equals the configuration's and its tensors have the model's names,
shapes and dtypes and are finite (checked on every message, not only the first). A newer learner
life (a restarted learner, whose versions may be lower) is believed from then on and its
acknowledgements counted afresh; an earlier life's messages are refused.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

import torch

from common.config import Config, config_from_dict
from common.errors import ConfigError
from common.model.policy import AttentionModel
from common.quantum.remote import GatewayClient, attach_gateway
from common.rerun_log import Recorder
from common.vrp.generate import actor_data_seed, baseline_uniforms, training_batch, training_starts
from common.wire.messages import RolloutBatch, WeightsMessage, WireError

log = logging.getLogger(__name__)

KINDS = ("policy", "baseline")
# orientation, the stop event, the progress display -> the QPU gateway's client (actors/__main__.py)
GatewayFor = Callable[[str, threading.Event, Callable[[int, int, float], None] | None], GatewayClient]


class ActorCore:
    """The models, their versions and learner lives, the weights waiting, the batch a seed makes."""

    def __init__(self, actor_id: str, incarnation: int, cfg: Config | None = None,
                 gateway_for: GatewayFor | None = None, recorder: Recorder | None = None,
                 stop: threading.Event | None = None) -> None:
        """`cfg` None: the learner's, from its first weights; `gateway_for`: orientation -> the QPU
        gateway's client, made once the configuration is known; `stop` ends a batch at the gateway."""
        self.actor_id = actor_id
        self.incarnation = incarnation
        self.cfg = cfg
        self.gateway_for = gateway_for
        self.gateway: GatewayClient | None = None
        self.recorder = recorder or Recorder(None, f"actor-{actor_id}")
        self.stop = stop or threading.Event()
        self.models: dict[str, AttentionModel] = {}
        self.versions = {"policy": -1, "baseline": -1}
        self.baseline_needed = False
        self.baseline_on_gateway = False  # its quantum heads estimated by a gateway (shots)
        self.learner_life = -1  # the newest learner life seen (0 for all without a learner key)
        self.acked_version = -1  # the learner's version when it last acknowledged one of our batches
        self.loads = 0
        self.rejected: dict[str, int] = {}  # weights/acks payloads refused, by reason
        self._loaded_life = {"policy": -1, "baseline": -1}
        self._pending: dict[str, tuple[WeightsMessage, int]] = {}  # kind -> (message, learner life)
        self._lock = threading.Lock()

    @property
    def version(self) -> int:
        return self.versions["policy"]

    @property
    def policy(self) -> AttentionModel | None:
        return self.models.get("policy")

    @property
    def baseline(self) -> AttentionModel | None:
        return self.models.get("baseline")

    def reject(self, reason: str, detail: object) -> None:
        """Count and log a refused payload (`weights` or `acks`)."""
        with self._lock:
            self._rejected_locked(reason, detail)

    def _rejected_locked(self, reason: str, detail: object) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        log.warning("ignored a %s message: %s", reason, detail)

    # ------------------------------------------------------------------ weights
    def offer(self, body: bytes, life: int, kind: str) -> bool:
        """Take an authenticated weights body (of learner `life`, expected to be `kind`) as waiting if
        it is newer: the header is read first (kind, version), so an old or replayed message costs no
        tensor decoding. True when authentic and of this learner life (newer or not)."""
        try:
            head = WeightsMessage.decode(body, load=False)
            if head.kind != kind:
                raise WireError(f"{head.kind} weights where {kind} weights belong")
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
            self.reject("weights", exc)
            return False
        with self._lock:
            if self._newer_locked(msg, life):  # still: another callback may have offered a newer one meanwhile
                self._pending[msg.kind] = (msg, life)
        return True

    def note_ack(self, life: int, version: int | None) -> bool:
        """An acknowledgement message of learner `life`, at `version` when it acknowledges one of our
        batches (None: only others'); False (refused) for an earlier life."""
        with self._lock:
            if not self._see_life_locked(life):
                self._rejected_locked("acks", "acks of an earlier learner life")
                return False
            if version is not None:
                self.acked_version = max(self.acked_version, version)
            return True

    def pending_version(self) -> int:
        """The version of the policy weights waiting to be loaded, -1 when none is."""
        with self._lock:
            return self._pending["policy"][0].version if "policy" in self._pending else -1

    def _see_life_locked(self, life: int) -> bool:
        if life < self.learner_life:
            return False
        if life > self.learner_life:
            self.learner_life, self.acked_version = life, -1
        return True

    def _newer_locked(self, msg: WeightsMessage, life: int) -> bool:
        """Whether (life, version) of `msg` is newer than both what is loaded and what is waiting."""
        held = (self._loaded_life[msg.kind], self.versions[msg.kind])
        cur = self._pending.get(msg.kind)
        new = (life, msg.version)
        return new > held and (cur is None or new > (cur[1], cur[0].version))

    def apply_pending(self) -> bool:
        """Load the newer weights waiting, each checked against its model; True when the policy changed."""
        with self._lock:
            pending, self._pending = self._pending, {}
        changed = False
        for kind in KINDS:
            if kind not in pending:
                continue
            msg, life = pending[kind]
            model = self._model_for(kind, msg)
            problem = self._fits(msg, model)
            if problem is not None:
                self.reject("weights", f"{kind} version {msg.version} not loaded: {problem}")
                continue
            model.load_state_dict(msg.state)
            self.versions[kind] = msg.version
            self._loaded_life[kind] = life
            if kind == "policy":
                self.baseline_needed = msg.baseline_needed
                self.loads += 1
                changed = True
        return changed

    def _model_for(self, kind: str, msg: WeightsMessage) -> AttentionModel:
        """The model `kind`'s weights load into, made at the first message (on the gateway if it has one)."""
        if kind not in self.models:
            model = self._model(msg)
            on_gateway = attach_gateway(model, self._gateway()) > 0
            if kind == "baseline":
                model.eval()
                self.baseline_on_gateway = on_gateway
            self.models[kind] = model
        return self.models[kind]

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
            path = f"actors/{self.actor_id}/gateway"

            def show(done: int, total: int, seconds: float) -> None:  # the batch in flight, in Rerun
                self.recorder.scalars(path, {"answered_share": done / max(1, total), "jobs_answered": done,
                                             "seconds": seconds}, None)
                if done >= total:  # one point per batch: its wait for the gateway (the live view plots it)
                    self.recorder.scalars(path, {"batch_seconds": seconds}, None)

            # a stop ends the batch in flight at the gateway
            self.gateway = self.gateway_for(self.cfg.model.orientation, self.stop,
                                            show if self.recorder.enabled else None)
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

    # ------------------------------------------------------------------ one batch
    @torch.no_grad()
    def rollout(self, seq: int, sampler: torch.Generator) -> RolloutBatch:
        """Batch `seq` of this incarnation: the instances of its data seed sampled under the policy,
        and the baseline policy's episodes when the learner asks for them."""
        policy, baseline = self.policy, self.baseline
        assert policy is not None and self.cfg is not None
        seed = actor_data_seed(self.cfg.train.seed, self.actor_id, self.incarnation, seq)
        inst = training_batch(self.cfg, seed)
        policy.train()  # the learner recomputes log-likelihoods in train mode on the same batch
        roll = policy.decode(inst, "sample", sampler, first=training_starts(self.cfg, seed, inst), count_first=False)
        bl, bl_version = None, None
        if self.baseline_needed and baseline is not None and not self.baseline_on_gateway:
            # the baseline policy's episodes as the learner makes them: greedy, or sampled (the
            # paper) from the batch's own numbers, so the learner can check them in one pass. A
            # gateway's heads are estimates the learner cannot check: then it rolls out itself.
            mode = self.cfg.train.baseline_decode
            bl = baseline.decode(inst, mode, uniforms=None if mode == "greedy" else baseline_uniforms(seed, inst))
            bl_version = self.versions["baseline"]
        return RolloutBatch(self.actor_id, self.incarnation, seq, self.version, bl_version, inst, roll.actions,
                            roll.cost, roll.log_likelihood, None if bl is None else bl.cost, seed,
                            None if bl is None else bl.actions)


UNACKED_SLACK = 8  # batches kept for a resend beyond max_inflight (sent "anyway" after an ack timeout)


class Unacked:
    """The batches sent and not yet acknowledged: the credit a new batch waits for, and the sealed
    payloads resent when a learner out of reach is back (at most `max_inflight` + UNACKED_SLACK
    kept; older ones are past resending)."""

    def __init__(self, max_inflight: int) -> None:
        self.max_inflight = max_inflight
        self.acked = -1  # the highest sequence number the learner acknowledged
        self.resent = 0
        self._payloads: dict[int, bytes] = {}

    def ack(self, seq: int) -> None:
        self.acked = max(self.acked, seq)

    def sent(self, seq: int, payload: bytes) -> None:
        self._payloads[seq] = payload
        for old in [q for q in self._payloads if q <= self.acked or q < seq - self.max_inflight - UNACKED_SLACK]:
            del self._payloads[old]

    def waiting(self, seq: int) -> bool:
        """Whether batch `seq` must wait for credit (`max_inflight` batches unacknowledged)."""
        return seq - self.acked - 1 >= self.max_inflight

    def to_resend(self) -> list[bytes]:
        """The kept payloads the learner has not acknowledged, oldest first (counted as resent)."""
        out = [self._payloads[q] for q in sorted(self._payloads) if q > self.acked]
        self.resent += len(out)
        return out

