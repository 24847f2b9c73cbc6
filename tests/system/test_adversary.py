"""Hostile and failing peers against real processes on real Zenoh (127.0.0.1, scouting off).

A second Zenoh session joins the run's loopback port -- as anyone on the machine could -- and
forges weights (a future version, another model, NaN tensors, a tag from a wrong secret),
acknowledgements and the learner's liveliness token, spoofs actor ids and replays genuine
batches. The run must finish with rc 0, every genuine batch counted once and finite weights.
Then the supervision: a killed gateway is restarted and the actors carry on; every actor stopped
ends the run with an error; a kill -9 of the launcher leaves no process behind, the viewer
included."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
import tomllib
from pathlib import Path

import torch

from common.config import config_from_dict
from common.model.policy import AttentionModel
from common.vrp import generate
from common.wire import keys
from common.wire.auth import RunAuth
from common.wire.messages import AckMessage, RolloutBatch, WeightsMessage
from common.wire.session import free_port, open_session
from learner.checkpoint import load_checkpoint
from tests.helpers import SMALL, held
from tests.helpers import launch_run as _launch
from tests.helpers import metrics as _metrics
from tests.helpers import pids as _pids
from tests.helpers import wait_for as _wait


class Adversary:
    """A peer without the run secret: listens to everything, then forges and replays."""

    def __init__(self, run: str, endpoint: str, run_dir: Path) -> None:
        self.run, self.endpoint, self.run_dir = run, endpoint, run_dir
        self.rollouts: list[tuple[str, bytes]] = []
        self.weights: list[bytes] = []
        self.sent = {"forged_weights": 0, "forged_rollouts": 0, "replays": 0, "forged_acks": 0, "tokens": 0}
        self.done = threading.Event()
        self.error: BaseException | None = None

    def versions(self) -> list[int]:
        return [WeightsMessage.peek(RunAuth.unverified_body(p))[1] for p in self.weights]

    def run_attacks(self) -> None:
        try:
            self._attack()
        except BaseException as exc:  # reported by the test
            self.error = exc
        finally:
            self.done.set()

    def _attack(self) -> None:
        run = self.run
        with open_session(connect=[self.endpoint]) as s:
            subs = [s.declare_subscriber(keys.rollouts(run), lambda m: self.rollouts.append(
                        (str(m.key_expr), m.payload.to_bytes()))),
                    s.declare_subscriber(keys.weights(run), lambda m: self.weights.append(m.payload.to_bytes()))]
            _wait(lambda: len(self.rollouts) >= 8 and (self.run_dir / "config.toml").exists(), 300)
            cfg = config_from_dict(tomllib.loads((self.run_dir / "config.toml").read_text()))
            model = AttentionModel(cfg)
            nan_state = {k: (torch.full_like(v, float("nan")) if v.is_floating_point() else v)
                         for k, v in model.state_dict().items()}
            other = config_from_dict({**cfg.to_dict(), "model": {**cfg.to_dict()["model"], "embed_dim": 16}})
            wkey = keys.weights(run)
            forged = [WeightsMessage("policy", (1 << 63) - 1, cfg.model_hash(), 0, model.state_dict(), True,
                                     cfg.to_dict()),
                      WeightsMessage("policy", 10 ** 6, other.model_hash(), 0, AttentionModel(other).state_dict(),
                                     True, other.to_dict()),
                      WeightsMessage("policy", 10 ** 6, cfg.model_hash(), 0, nan_state, True, cfg.to_dict())]
            key0, genuine = next((k, p) for k, p in self.rollouts if k.endswith("/a0"))
            body = RunAuth.unverified_body(genuine)
            batch = RolloutBatch.decode(body)
            inst = generate(cfg.problem, cfg.train.batch_size, batch.data_seed)
            fake = RolloutBatch("a0", batch.incarnation, batch.seq + 10_000, batch.policy_version, None, inst,
                                batch.actions, torch.full_like(batch.cost, -1000.0), batch.log_likelihood, None,
                                batch.data_seed)
            # the actors held (SIGSTOP) while the attacks go out, so that the run cannot end before the
            # learner has judged them (on a fast machine it could); they read what came meanwhile on SIGCONT
            actors = _pids("-m actors", f"--run-id {run}")
            log = self.run_dir / "logs" / "learner.log"
            assert len(actors) == 2, actors
            with held(*actors):
                for f in forged:
                    s.put(wkey, f.encode())
                s.put(wkey, RunAuth(os.urandom(32)).seal(wkey, forged[0].encode()))  # a tag from a wrong secret
                self.sent["forged_weights"] = len(forged) + 1
                s.put(wkey, self.weights[0])  # a genuine, old version: authentic, ignored as older
                # acknowledgements that would release every actor's credit
                s.put(keys.acks(run), AckMessage(1 << 62, {f"a{i}:{n}": 10 ** 9 for i in range(2) for n in range(3)})
                      .encode())
                self.sent["forged_acks"] = 1
                for k, p in self.rollouts[:5]:  # replays of genuine batches on their own keys
                    s.put(k, p)
                    self.sent["replays"] += 1
                # spoofed actor ids: a genuine a0 batch moved to a1's key; an unsealed batch on a0's key;
                # after the replays, so that once these three are refused (logged) the replays were screened
                s.put(keys.rollouts(run, "a1"), genuine)
                s.put(key0, body)
                s.put(key0, fake.encode())
                self.sent["forged_rollouts"] = 3
                _wait(lambda: log.read_text().count("rejected a rollout batch") >= 3, 60)
                # the learner's token, declared and withdrawn by us; and a stranger's learner token
                for ident in ("0", "evil"):
                    tok = s.liveliness().declare_token(keys.alive(run, "learner", ident))
                    time.sleep(0.5)
                    tok.undeclare()
                    self.sent["tokens"] += 1
            time.sleep(1.0)
            for sub in subs:
                sub.undeclare()


def test_hostile_peer_changes_nothing_and_genuine_batches_count_once(tmp_path: Path) -> None:
    port = free_port()
    run_dir = tmp_path / "hostile"
    p = _launch(tmp_path, "hostile", "--actors", "2", "--epochs", "3", "--batches", "40", "--port", str(port), *SMALL)
    adv = Adversary("hostile", f"tcp/127.0.0.1:{port}", run_dir)
    t = threading.Thread(target=adv.run_attacks, daemon=True)
    t.start()
    out, _ = p.communicate(timeout=600)
    adv.done.wait(60)
    assert adv.error is None, repr(adv.error)
    assert p.returncode == 0, out
    assert "restarting" not in out  # no actor stopped or crashed
    stats = json.loads((run_dir / "learner_stats.json").read_text())
    assert stats["accepted"] == 120 and stats["version"] == 120
    assert stats["rejected"] == {"unauthenticated": adv.sent["forged_rollouts"]}
    assert stats["duplicates"] == adv.sent["replays"]
    assert sum(stats["received"].values()) == stats["accepted"] + stats["dropped_stale"]
    for src, seqs in stats["seen"].items():  # each genuine batch once
        assert len(seqs) == len(set(seqs)) == stats["received"][src]
    sent = {f"{a['actor']}:{a['incarnation']}": a for a in
            (json.loads(f.read_text()) for f in (run_dir / "actors").glob("*.json"))}
    assert set(sent) == set(stats["received"])
    for a in sent.values():
        assert a["rejected"].get("weights", 0) >= adv.sent["forged_weights"]
        assert a["rejected"].get("acks", 0) >= adv.sent["forged_acks"]
        assert a["version"] < 1 << 20  # never adopted the forged future version
    log = (run_dir / "logs" / "learner.log").read_text()
    assert log.count("actor a0 joined") == 1 and log.count("actor a1 joined") == 1
    final = load_checkpoint(run_dir)
    assert final["version"] == 120
    assert all(bool(torch.isfinite(v).all()) for v in final["model"].values() if v.is_floating_point())
    assert [int(r["epoch"]) for r in _metrics(run_dir)] == [0, 1, 2]
    assert not _pids("--run-id hostile")


def test_a_killed_gateway_is_restarted_and_the_actors_carry_on(tmp_path: Path) -> None:
    quantum = ["--preset", "paper", "--batch-size", "16", "--set", "model.embed_dim=16", "--set", "model.ff_hidden=32",
               "--set", "model.encoder_layers=1", "--set", "model.classical_heads=0", "--set", "model.quantum_heads=2",
               "--set", "model.decoder_heads=2", "--set", "train.val_size=64", "--set", "train.ttest_size=64"]
    p = _launch(tmp_path, "gw", "--actors", "1", "--gateway", "--gateway-arg=--backend=exact", "--epochs", "2",
                "--batches", "12", *quantum)
    ckdir = tmp_path / "gw"
    _wait(lambda: (ckdir / "logs" / "learner.log").exists() and "epoch 0:" in (ckdir / "logs" / "learner.log")
          .read_text(), 300)
    victim = _pids("-m qpu_gateway", "--run-id gw")
    assert len(victim) == 1
    os.kill(victim[0], signal.SIGKILL)
    out, _ = p.communicate(timeout=600)
    assert p.returncode == 0, out
    assert "gateway exited with code -9" in out and "gateway exited while the learner runs: restarting it" in out
    assert "did not stop" not in out  # every role stopped when asked (an actor no longer waits out a gateway batch)
    stats = json.loads((ckdir / "learner_stats.json").read_text())
    assert stats["accepted"] == 24
    gw_log = (ckdir / "logs" / "gateway.log").read_text()
    assert gw_log.count("--- start") == 2
    answered = [int(line.split("stopped: ")[1].split()[0]) for line in gw_log.splitlines() if "stopped: " in line]
    assert len(answered) == 1 and answered[0] > 0  # the restarted gateway served the actor's jobs to the end
    assert not _pids("--run-id gw")


def test_every_actor_stopped_ends_the_run_with_an_error(tmp_path: Path) -> None:
    """SIGSTOP both actors: their liveliness lapses with their Zenoh lease, the watchdog ends the
    run (rc 2, a message naming the checkpoint), the learner writes its final checkpoint."""
    p = _launch(tmp_path, "dog", "--actors", "2", "--epochs", "50", "--batches", "10", "--watchdog", "4", *SMALL)
    run_dir = tmp_path / "dog"
    _wait(lambda: (run_dir / "metrics.csv").exists(), 300)
    actors = _pids("-m actors", "--run-id dog")
    assert len(actors) == 2
    for pid in actors:
        os.kill(pid, signal.SIGSTOP)
    out, _ = p.communicate(timeout=300)
    assert p.returncode == 2, out
    assert "no actor has been alive for 4 s" in out and "--resume dog" in out
    assert "ckpt_" in out  # names a checkpoint, one that exists
    assert load_checkpoint(run_dir)["version"] >= 10
    _wait(lambda: not _pids("--run-id dog"), 60)


def test_kill_9_of_the_launcher_leaves_no_process_behind(tmp_path: Path) -> None:
    web = free_port()
    p = _launch(tmp_path, "orphan", "--actors", "1", "--epochs", "50", "--batches", "10", "--serve", "--web-port",
                str(web), *SMALL)
    _wait(lambda: (tmp_path / "orphan" / "metrics.csv").exists(), 300)
    viewer = _pids("--web-viewer-port", str(web))
    roles = _pids("--run-id orphan")
    assert len(viewer) == 1 and len(roles) == 3  # the served viewer; the launcher, the learner and the actor
    os.kill(p.pid, signal.SIGKILL)
    p.communicate(timeout=60)
    _wait(lambda: not _pids("--run-id orphan") and not _pids("--web-viewer-port", str(web)), 120)
