"""An insider: an actor of the run with its own identity key (as launch.local gives one to each
actor) and the learner's public key, against real processes on real Zenoh (127.0.0.1, scouting off).

A learner (with the run secret and its own signing key) and one genuine actor (its own identity
key) run as processes; a third peer, actor a9, uses every power an actor has: its own or another
batch's data seed, inflated baseline claims and baseline routes that are not the baseline
policy's, a forged log-likelihood, a batch claiming another actor, a batch on another actor's key,
a burst of batches, an oversized payload; weights at version 2^62 and acks that would release
every credit, sealed with the run secret itself (what a compromised gateway could); a query for
the weights without a token, or with a token from the past, gets no answer. Each is
refused and counted by reason; the genuine actor's batches are all counted once; the run finishes
with finite weights and no stall (every update from the genuine actor but the insider's one honest
batch)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch
import zenoh

from common.config import config_from_dict
from common.model.policy import AttentionModel
from common.vrp.generate import actor_data_seed, training_batch
from common.wire import keys
from common.wire.auth import ENV as SECRET_ENV
from common.wire.auth import IDENTITY_ENV, RunAuth, new_secret
from common.wire.messages import AckMessage, RolloutBatch, WeightsMessage
from common.wire.session import free_port, open_session
from common.wire.signing import KEY_ENV, PUB_ENV, LearnerSigner, LearnerVerifier
from learner.checkpoint import load_checkpoint
from tests.helpers import ENV, SMALL
from tests.helpers import wait_for as _wait

RUN = "insider"
UPDATES = 100
BURST = 20


def _weights(s, auth: RunAuth, learner: LearnerVerifier, key: str) -> WeightsMessage | None:
    """The learner's weights on `key`, asked with `auth`'s token and checked by the learner's
    signature (what an actor holding only its own identity key does)."""
    for r in s.get(key, payload=auth.query_token(key), timeout=2.0):
        if r.ok is not None:
            body, _ = learner.open(key, RunAuth.untagged(r.ok.payload.to_bytes()))
            return WeightsMessage.decode(body)
    return None


class Insider:
    """Actor "a9" (incarnation 5) with its own identity key: one honest batch, then each power once."""

    def __init__(self, auth: RunAuth, policy: WeightsMessage, baseline: WeightsMessage) -> None:
        self.auth = auth
        self.cfg = config_from_dict(policy.config)
        self.policy = AttentionModel(self.cfg)
        self.policy.load_state_dict(policy.state)
        self.baseline = AttentionModel(self.cfg).eval()
        self.baseline.load_state_dict(baseline.state)
        self.version, self.baseline_version = policy.version, baseline.version

    def batch(self, seq: int, seed: int | None = None, actor: str = "a9") -> RolloutBatch:
        """The honest batch `seq` of `actor` (incarnation 5), or drawn from data seed `seed`."""
        seed = actor_data_seed(self.cfg.train.seed, actor, 5, seq) if seed is None else seed
        inst = training_batch(self.cfg, seed)
        with torch.no_grad():
            roll = self.policy.train().decode(inst, "sample", torch.Generator().manual_seed(seq))
            bl = self.baseline.decode(inst, "greedy")
        return RolloutBatch(actor, 5, seq, self.version, self.baseline_version, inst, roll.actions, roll.cost,
                            roll.log_likelihood, bl.cost, seed, bl.actions)

    def attacks(self) -> list[tuple[str, str, bytes]]:
        """(expected reason, key, sealed payload) for each power."""
        own = keys.rollouts(RUN, "a9")

        def sealed(key: str, b: RolloutBatch) -> bytes:
            return self.auth.seal(key, b.encode())

        b1, b2, b3, b4, b5 = (self.batch(i) for i in range(1, 6))
        out = [
            ("wrong_data", own, sealed(own, self.batch(1, seed=42))),  # a seed of its choice
            ("wrong_data", own, sealed(own, self.batch(1, seed=actor_data_seed(self.cfg.train.seed, "a9", 5, 0)))),
            ("wrong_data", own, sealed(own, self.batch(1, seed=actor_data_seed(self.cfg.train.seed, "a0", 0, 1)))),
            ("baseline_mismatch", own, sealed(own, replace(b2, baseline_cost=2 * b2.baseline_cost))),
            ("baseline_mismatch", own, sealed(own, replace(b3, baseline_cost=b3.cost, baseline_actions=b3.actions))),
            ("likelihood_range", own, sealed(own, replace(b4, log_likelihood=torch.full_like(b4.cost, -1e9)))),
            ("wrong_actor", own, sealed(own, self.batch(5, actor="a0"))),  # a batch of a0's on its own key
            ("unauthenticated", keys.rollouts(RUN, "a0"), sealed(keys.rollouts(RUN, "a0"), b5)),  # a0's key: not its
            ("oversized", own, self.auth.seal(own, os.urandom(8 << 20))),
        ]
        # a burst: judged in turn, those beyond the credit refused unjudged
        return out + [("cost_mismatch", own, sealed(own, replace(b, cost=b.cost + 1)))
                      for b in (self.batch(100 + i) for i in range(BURST))]


def test_an_insider_actor_changes_nothing_but_its_own_honest_work(tmp_path: Path) -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    signer = LearnerSigner.new()
    auth_hex, private, public = new_secret(), signer.private_hex, signer.public_hex
    run = RunAuth(bytes.fromhex(auth_hex))  # the learner's; the actors get their own keys only
    a9 = RunAuth.from_identity(run.identity_text("a9"), "the insider")
    learner_key = LearnerVerifier(public, "the learner's public key")
    log_file = tmp_path / "learner.out"
    learner = subprocess.Popen(
        [sys.executable, "-m", "learner", "--run-id", RUN, "--runs-dir", str(tmp_path), "--listen", endpoint,
         "--epochs", "1", "--batches", str(UPDATES), *SMALL, "--set", "train.warmup_epochs=0"],
        stdout=log_file.open("w"), stderr=subprocess.STDOUT, text=True,
        env={**ENV, SECRET_ENV: auth_hex, KEY_ENV: private, PUB_ENV: public})

    def refusals() -> int:  # the learner's one log line per refusal
        return log_file.read_text().count("rejected a rollout batch")

    actor_env = {**ENV, SECRET_ENV: "", IDENTITY_ENV: run.identity_text("a0"), PUB_ENV: public}  # as launch.local
    stats_file = tmp_path / "a0.json"
    actor = None
    try:
        with open_session(connect=[endpoint]) as s:
            got: dict[str, WeightsMessage] = {}

            def weights() -> bool:
                for kind, key in (("policy", keys.weights(RUN)), ("baseline", keys.baseline(RUN))):
                    if kind not in got and (w := _weights(s, a9, learner_key, key)) is not None:
                        got[kind] = w
                return len(got) == 2

            _wait(weights, 120)
            insider = Insider(a9, got["policy"], got["baseline"])
            attacks = insider.attacks()
            # without the secret nothing answers: neither the weights nor the configuration
            assert not [r for r in s.get(keys.weights(RUN), timeout=1.0) if r.ok is not None]
            past = (time.time_ns() - 10 ** 12).to_bytes(8, "big")  # a token from the past (captured, replayed)
            token = a9.seal("query:" + keys.weights(RUN), past + b"a9")
            assert not [r for r in s.get(keys.weights(RUN), payload=token, timeout=1.0) if r.ok is not None]
            # the insider first, before the genuine actor starts: the learner, which needs the genuine
            # actor's batches to finish, is still running when every attack has been refused
            s.put(keys.rollouts(RUN, "a9"), a9.seal(keys.rollouts(RUN, "a9"), insider.batch(0).encode()))
            for i, (_, key, payload) in enumerate(attacks[:-BURST]):  # one at a time: each judged
                s.put(key, payload)
                _wait(lambda i=i: refusals() == i + 1, 60)
            for _, key, payload in attacks[-BURST:]:  # then all at once (none dropped on the way)
                s.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
            _wait(lambda: refusals() == len(attacks), 60)  # judged in turn or refused over the credit
            actor = subprocess.Popen([sys.executable, "-m", "actors", "--run-id", RUN, "--actor-id", "a0",
                                      "--incarnation", "0", "--connect", endpoint, "--stats", str(stats_file)],
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=actor_env)
            _wait(lambda: (w := _weights(s, a9, learner_key, keys.weights(RUN))) is not None and w.version >= 3, 120)
            # what only the learner may say, sealed with the run secret itself (as a compromised gateway,
            # which holds it, could) but not signed by the learner's key, while the genuine actor runs
            forged = WeightsMessage("policy", 1 << 62, insider.cfg.model_hash(), 0, insider.policy.state_dict(),
                                    True, insider.cfg.to_dict())
            s.put(keys.weights(RUN), run.seal(keys.weights(RUN), forged.encode()))
            s.put(keys.acks(RUN), run.seal(keys.acks(RUN), AckMessage(1 << 62, {"a0:0": 10 ** 9}).encode()))
            learner.wait(timeout=600)
        actor_out, _ = actor.communicate(timeout=120)
        out = log_file.read_text()
    finally:
        for p in (learner, actor):
            if p is not None and p.poll() is None:
                p.kill()
    assert learner.returncode == 0, out
    assert actor.returncode == 0, actor_out
    stats = json.loads((tmp_path / RUN / "learner_stats.json").read_text())
    want: dict[str, int] = {}
    for reason, _, _ in attacks:
        want[reason] = want.get(reason, 0) + 1
    burst = want.pop("cost_mismatch")
    rejected = dict(stats["rejected"])
    assert rejected.pop("cost_mismatch", 0) + rejected.pop("over_credit", 0) == burst
    assert rejected == want  # every other power refused by its name, nothing else refused
    assert stats["version"] == stats["accepted"] == UPDATES  # no stall
    a0 = json.loads(stats_file.read_text())
    assert a0["rejected"].get("weights", 0) >= 1 and a0["rejected"].get("acks", 0) >= 1
    assert a0["version"] < 1 << 20  # never adopted the forged version
    seen = stats["seen"]
    assert sorted(seen["a0:0"]) == list(range(len(seen["a0:0"])))  # the genuine batches, each once, in order
    assert stats["received"]["a0:0"] == len(seen["a0:0"]) and seen["a9:5"] == [0]  # and the insider's honest one
    assert stats["verified_baselines"] >= stats["accepted"] - 1
    assert stats["unauthenticated_queries"] == 2
    final = load_checkpoint(tmp_path / RUN)
    assert final["version"] == UPDATES
    assert all(bool(torch.isfinite(v).all()) for v in final["model"].values() if v.is_floating_point())
