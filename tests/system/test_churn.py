"""Actor churn: 5,000 actor incarnations in one real run (a learner process, real Zenoh on
127.0.0.1, scouting off), four actor ids at a time, each incarnation sending one genuine batch
sealed with its actor's own identity key and waiting for its acknowledgement as an actor does
(`actors/worker.py` `_wait_credit`, 10 s at most).

Before the acknowledgements were bounded, the learner named every (actor, incarnation) it had ever
acknowledged, and actors refuse an ack message of more than MAX_ACKS (4,096) entries: from the
4,097th incarnation on, every batch waited the whole timeout. Here every ack message is decoded and
checked by the learner's signature as an actor does, its size stays within ACK_WINDOW, no batch
waits the timeout, and every batch is trained on once. A tiny model on CVRP5 keeps each update to
a few milliseconds (the test is of the bookkeeping, not of learning).
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import torch

from common.config import config_from_dict
from common.model.policy import AttentionModel
from common.vrp.generate import actor_data_seed, training_batch
from common.wire import keys
from common.wire.auth import ENV as SECRET_ENV
from common.wire.auth import RunAuth, new_secret
from common.wire.messages import MAX_ACKS, AckMessage, RolloutBatch, WeightsMessage
from common.wire.session import free_port, open_session
from common.wire.signing import KEY_ENV, PUB_ENV, LearnerSigner, LearnerVerifier
from learner.distributed import ACK_WINDOW
from tests.helpers import ENV
from tests.helpers import wait_for as _wait

RUN = "churn"
INCARNATIONS = 5000
ACTORS = ("a0", "a1", "a2", "a3")  # four actor ids at once, each one batch in flight, incarnations in turn
ACK_TIMEOUT = 10.0  # an actor's (ActorOptions.ack_timeout)
TINY = ["--preset", "kool-cvrp20", "--batch-size", "2", "--set", "problem.num_customers=5",
        "--set", "model.embed_dim=8", "--set", "model.ff_hidden=16", "--set", "model.encoder_layers=1",
        "--set", "model.classical_heads=2", "--set", "model.decoder_heads=2", "--set", "train.baseline=exponential",
        "--set", "train.warmup_epochs=0", "--set", "train.val_size=8",
        "--set", "train.max_policy_lag=8"]  # four batches in flight: none stale


class Client:
    """What an actor does with the learner's messages: the newest signed weights adopted, every
    ack message decoded (MAX_ACKS) and checked by the learner's signature, its size recorded."""

    def __init__(self, learner: LearnerVerifier) -> None:
        self.learner = learner
        self.weights: WeightsMessage | None = None
        self.acked: dict[str, int] = {}
        self.sizes: list[int] = []
        self.refused = 0
        self.lock = threading.Condition()

    def on_weights(self, sample) -> None:
        body, _ = self.learner.open(keys.weights(RUN), RunAuth.untagged(sample.payload.to_bytes()))
        w = WeightsMessage.decode(body)
        with self.lock:
            if self.weights is None or w.version > self.weights.version:
                self.weights = w

    def on_acks(self, sample) -> None:
        try:
            body, _ = self.learner.open(keys.acks(RUN), RunAuth.untagged(sample.payload.to_bytes()))
            msg = AckMessage.decode(body)
        except Exception:
            with self.lock:
                self.refused += 1
            return
        with self.lock:
            self.sizes.append(len(msg.acks))
            self.acked.update(msg.acks)
            self.lock.notify_all()

    def wait_ack(self, source: str, sent: float) -> float:
        """Seconds from `sent` until `source`'s batch 0 is acknowledged (ACK_TIMEOUT at most, as an
        actor waits)."""
        with self.lock:
            self.lock.wait_for(lambda: self.acked.get(source, -1) >= 0, max(0.0, sent + ACK_TIMEOUT - time.monotonic()))
        return time.monotonic() - sent


def test_five_thousand_incarnations_keep_acks_bounded_and_no_batch_waits(tmp_path: Path) -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    signer = LearnerSigner.new()
    secret = new_secret()
    run = RunAuth(bytes.fromhex(secret))
    auths = {a: RunAuth.from_identity(run.identity_text(a), f"actor {a}") for a in ACTORS}  # each its own key
    a0 = auths["a0"]
    log_file = tmp_path / "learner.out"
    learner = subprocess.Popen(
        [sys.executable, "-m", "learner", "--run-id", RUN, "--runs-dir", str(tmp_path), "--listen", endpoint,
         "--epochs", "1", "--batches", str(INCARNATIONS), "--threads", "1", *TINY],
        stdout=log_file.open("w"), stderr=subprocess.STDOUT, text=True,
        env={**ENV, SECRET_ENV: secret, KEY_ENV: signer.private_hex, PUB_ENV: signer.public_hex})
    client = Client(LearnerVerifier(signer.public_hex, "the learner's public key"))
    waits: list[float] = []
    torch.set_num_threads(1)
    try:
        with open_session(connect=[endpoint]) as s:
            subs = [s.declare_subscriber(keys.weights(RUN), client.on_weights),
                    s.declare_subscriber(keys.acks(RUN), client.on_acks)]

            def first_weights() -> bool:
                for r in s.get(keys.weights(RUN), payload=a0.query_token(keys.weights(RUN)), timeout=2.0):
                    if r.ok is not None:
                        client.on_weights(r.ok)
                return client.weights is not None

            _wait(first_weights, 120)
            assert client.weights is not None
            cfg = config_from_dict(client.weights.config)
            policy = AttentionModel(cfg)
            loaded = -1
            inflight: dict[str, tuple[str, float]] = {}  # actor id -> (its incarnation's source, when sent)
            for inc in range(INCARNATIONS):  # actor ids in turn, each incarnation one batch
                actor = ACTORS[inc % len(ACTORS)]
                if actor in inflight:  # one batch in flight per actor id (max_inflight 1): wait for its ack
                    source, sent = inflight.pop(actor)
                    waits.append(client.wait_ack(source, sent))
                w = client.weights
                if w.version != loaded:
                    policy.load_state_dict(w.state)
                    loaded = w.version
                seed = actor_data_seed(cfg.train.seed, actor, inc, 0)
                inst = training_batch(cfg, seed)
                with torch.no_grad():
                    roll = policy.train().decode(inst, "sample", torch.Generator().manual_seed(inc))
                batch = RolloutBatch(actor, inc, 0, w.version, None, inst, roll.actions, roll.cost,
                                     roll.log_likelihood, None, seed)
                key = keys.rollouts(RUN, actor)
                s.put(key, auths[actor].seal(key, batch.encode()))
                inflight[actor] = (f"{actor}:{inc}", time.monotonic())
            for source, sent in inflight.values():
                waits.append(client.wait_ack(source, sent))
            learner.wait(timeout=300)
            for sub in subs:
                sub.undeclare()
        out = log_file.read_text()
    finally:
        if learner.poll() is None:
            learner.kill()
    assert learner.returncode == 0, out
    stats = json.loads((tmp_path / RUN / "learner_stats.json").read_text())
    assert stats["accepted"] == stats["version"] == INCARNATIONS  # every batch trained on, each once
    assert len(stats["received"]) == INCARNATIONS and set(stats["received"].values()) == {1}
    assert not stats["rejected"] and stats["duplicates"] == 0
    assert client.refused == 0  # every ack message decoded and checked, as an actor does
    assert max(client.sizes) <= ACK_WINDOW < MAX_ACKS
    slow = [(i, round(t, 2)) for i, t in enumerate(waits) if t >= ACK_TIMEOUT]
    assert not slow, slow  # no incarnation waited the timeout
    print(f"{INCARNATIONS} incarnations; ack messages up to {max(client.sizes)} entries; longest wait "
          f"{max(waits):.3f} s (median {sorted(waits)[len(waits) // 2] * 1e3:.1f} ms)")
