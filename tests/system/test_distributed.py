"""The distributed actor-learner: real processes, real Zenoh on 127.0.0.1 (multicast scouting off)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch
import zenoh

from actors.worker import Actor, ActorOptions
from common.rerun_log import read_recording
from common.wire import keys
from common.wire.auth import RunAuth
from common.wire.messages import AckMessage, RolloutBatch, WeightsMessage
from common.wire.session import free_port, open_session
from learner.checkpoint import latest_checkpoint, load_checkpoint
from tests.helpers import ENV, SMALL, check_curves, held
from tests.helpers import launch_run as _launch
from tests.helpers import metrics as _metrics
from tests.helpers import pids as _pids
from tests.helpers import rollout_batch as _batch
from tests.helpers import wait_for as _wait
from tests.learning import check, learn


def _check_counting(run_dir: Path) -> dict:
    stats = json.loads((run_dir / "learner_stats.json").read_text())
    assert sum(stats["received"].values()) == stats["accepted"] + stats["dropped_stale"] + stats["skipped_steps"]
    assert stats["duplicates"] == 0
    for src, seqs in stats["seen"].items():
        assert len(seqs) == len(set(seqs)) == stats["received"][src]
    return stats


def test_two_actor_run_trains_and_counts_every_batch_once(tmp_path: Path) -> None:
    """4 epochs x 15 batches x 64 instances, 2 actors: the greedy validation cost ends below the case's
    bound and below the untrained cost (the learner's initial weights on its validation set); the
    bound lies between the spreads over seeds of this run and of the same run with the advantages
    shuffled (tests/learning.py, docs/testing.md). Every batch is counted once."""
    run = tmp_path / "two"
    got = learn("distributed", run)
    out, rows = got.out, _metrics(run)
    assert [int(r["epoch"]) for r in rows] == [0, 1, 2, 3]
    check(got, "distributed", "reinforce")
    stats = _check_counting(run)
    assert stats["accepted"] == 60 and stats["version"] == 60
    sent = {f"{s['actor']}:{s['incarnation']}": s["sent"]
            for s in (json.loads(f.read_text()) for f in (run / "actors").glob("*.json"))}
    assert set(stats["received"]) <= set(sent) and len(sent) == 2
    for src, seqs in stats["seen"].items():
        assert max(seqs) < sent[src]  # nothing received that was never sent
    assert "epoch 3:" in out
    assert re.search(r"^epoch \d: \d+/15 batches, \d+ inst/s, about \d+ s left in the epoch$", out, re.M), out
    assert not _pids("--run-id two")  # no orphans
    # one recording id across processes: the learner's curves equal metrics.csv; each actor's
    # latest sampled route is a set of depot-to-depot strips over its instance's nodes
    check_curves(run, read_recording(run / "recording.rrd"))
    for k in ("a0", "a1"):
        rec = read_recording(run / f"recording-actor-{k}.rrd")
        depot = np.array(rec[f"/actors/{k}/route/depot"]["Points2D:positions"][-1][0])
        nodes = np.array(rec[f"/actors/{k}/route/customers"]["Points2D:positions"][-1])
        strips = rec[f"/actors/{k}/route/trips"]["LineStrips2D:strips"][-1]
        visited = set()
        for strip in strips:
            strip = np.array(strip)
            assert np.allclose(strip[0], depot) and np.allclose(strip[-1], depot)
            for pt in strip[1:-1]:
                match = np.flatnonzero(np.abs(nodes - pt).max(1) < 1e-6)
                assert len(match) == 1
                visited.add(int(match[0]))
        assert visited == set(range(len(nodes)))  # every customer served


def test_late_joiner_gets_current_weights_at_once_across_ports(tmp_path: Path) -> None:
    """A learner on one loopback port; a hand-started actor session listening on another port and
    connecting to it; a second actor joins after 6 versions and gets version 6 from its first query."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    learner = subprocess.Popen([sys.executable, "-m", "learner", "--run-id", "late", "--runs-dir", str(tmp_path),
                                "--listen", endpoint, "--epochs", "1", "--batches", "50", *SMALL[:2], *SMALL[2:]],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=ENV)
    try:
        early = subprocess.run([sys.executable, "-m", "actors", "--run-id", "late", "--actor-id", "early",
                                "--connect", endpoint, "--max-batches", "6"], capture_output=True, text=True,
                               env=ENV, timeout=300)
        assert early.returncode == 0, early.stdout + early.stderr
        with open_session(listen=[f"tcp/127.0.0.1:{free_port()}"], connect=[endpoint]) as s:
            late = Actor(s, ActorOptions("late", "late", 1, join_timeout=30))
            versions: list[int] = []

            def seen() -> bool:
                late._fetch(keys.weights("late"))
                versions.append(late.core.pending_version())
                return versions[-1] == 6

            _wait(seen, 60)  # the first query already answers once the learner has handled the 6 batches
            assert late.core.apply_pending() and late.core.version == 6 and late.core.cfg is not None
            assert late.core.cfg.model.embed_dim == 32  # adopted the learner's configuration
    finally:
        learner.send_signal(signal.SIGTERM)
        out, _ = learner.communicate(timeout=120)
    assert learner.returncode == 0, out
    assert "actor early joined" in out and "actor early left" in out
    ck = load_checkpoint(latest_checkpoint(tmp_path / "late" / "checkpoints"))
    assert ck["version"] == 6 and ck["epoch_steps"] == 6  # the final checkpoint on SIGTERM, mid-epoch


def test_killed_actor_is_restarted_and_nothing_is_double_counted(tmp_path: Path) -> None:
    port = free_port()
    p = _launch(tmp_path, "kill", "--actors", "2", "--epochs", "3", "--batches", "60", "--port", str(port), *SMALL)
    versions: list[int] = []
    acked: set[str] = set()  # the sources (actor:incarnation) the learner has acknowledged a batch of
    with open_session(connect=[f"tcp/127.0.0.1:{port}"]) as s:
        def seen(m: zenoh.Sample) -> None:  # the launcher's secret is not ours: read the version only
            versions.append(WeightsMessage.peek(RunAuth.unverified_body(m.payload.to_bytes()))[1])

        def acks(m: zenoh.Sample) -> None:
            acked.update(AckMessage.decode(RunAuth.unverified_body(m.payload.to_bytes())).acks)

        subs = [s.declare_subscriber(keys.weights("kill"), seen), s.declare_subscriber(keys.acks("kill"), acks)]
        _wait(lambda: bool(versions) and max(versions) >= 8 and any(a.startswith("a0:") for a in set(acked)), 300)
        old = {a for a in set(acked) if a.startswith("a0:")}  # the first incarnation's
        victim = _pids("-m actors", "--run-id kill", "--actor-id a0")
        other = _pids("-m actors", "--run-id kill", "--actor-id a1")
        assert len(victim) == 1 and len(other) == 1
        # a1 held (SIGSTOP) while a0 is killed and restarted, until the learner has acknowledged a
        # batch of a0's new incarnation: on a fast machine a1 alone finished the budget before it started
        with held(*other):
            os.kill(victim[0], signal.SIGKILL)
            _wait(lambda: any(a.startswith("a0:") and a not in old for a in set(acked)), 120)
        for sub in subs:
            sub.undeclare()
    out, _ = p.communicate(timeout=600)
    assert p.returncode == 0, out
    run = tmp_path / "kill"
    stats = _check_counting(run)
    assert stats["accepted"] == 180 and stats["version"] == 180  # the learner kept stepping to the end
    assert len([k for k in stats["received"] if k.startswith("a0:")]) == 2  # two incarnations of a0
    log = (run / "logs" / "learner.log").read_text()
    assert log.count("actor a0 joined") == 2 and "actor a0 left" in log
    assert "restarting it" in out


def test_killed_learner_resumes_with_its_counters_and_optimizer(tmp_path: Path) -> None:
    p = _launch(tmp_path, "res", "--actors", "1", "--epochs", "2", "--batches", "20",
                "--learner-arg=--checkpoint-every", "--learner-arg=5", *SMALL)
    ckdir = tmp_path / "res" / "checkpoints"

    def checkpointed() -> bool:
        ck = latest_checkpoint(ckdir) if ckdir.exists() else None
        return ck is not None and load_checkpoint(ck)["version"] >= 10
    _wait(checkpointed, 300)
    victim, actor = _pids("-m learner", "--run-id res"), _pids("-m actors", "--run-id res")
    assert len(victim) == 1 and len(actor) == 1
    with held(*actor):  # so that the learner cannot finish before it is killed
        os.kill(victim[0], signal.SIGKILL)
    out, _ = p.communicate(timeout=120)
    assert p.returncode == 2 and "the learner died" in out and "--resume res" in out, out
    _wait(lambda: not _pids("--run-id res"), 30)  # the actor stopped too
    saved = load_checkpoint(latest_checkpoint(ckdir))
    v0 = saved["version"]
    assert v0 >= 10

    p = _launch(tmp_path, "res", "--actors", "1", "--resume", str(tmp_path / "res"), "--no-progress")
    out, _ = p.communicate(timeout=600)
    assert p.returncode == 0, out
    log = (tmp_path / "res" / "logs" / "learner.log").read_text()
    assert f"version {v0}" in log.split("resumed")[1].splitlines()[0]
    final = load_checkpoint(latest_checkpoint(ckdir))
    assert final["version"] == 40 and final["epoch"] == 2
    steps = {int(s["step"]) for s in final["optimizer"]["state"].values()}
    assert steps == {40}  # Adam's step count continued from the checkpoint, not from zero
    assert final["source"]["accepted"] == 40  # the counters continued too
    assert [int(r["epoch"]) for r in _metrics(tmp_path / "res")] == [0, 1]
    assert saved["baseline"].keys() == final["baseline"].keys()


def test_stale_and_garbled_batches_are_dropped_and_counted(tmp_path: Path) -> None:
    """An actor that loads new weights only every 6 batches, max_policy_lag 2: stale batches are
    dropped; garbage on the rollout key is logged and dropped; the learner finishes regardless."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    learner = subprocess.Popen([sys.executable, "-m", "learner", "--run-id", "st", "--runs-dir", str(tmp_path),
                                "--listen", endpoint, "--epochs", "1", "--batches", "12", *SMALL,
                                "--set", "train.max_policy_lag=2"],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=ENV)
    good = _batch(split=True)  # a paper-sized SDVRP batch: the wrong problem for this run
    garbage = [b"", b"\xff" * 10, b"not msgpack at all", RolloutBatch.encode(good)[:-7],
               RolloutBatch("x", 1, 0, 0, None, good.inst, good.actions, good.cost, good.log_likelihood,
                            None).encode()]  # wrong problem size for this run
    with open_session(connect=[endpoint]) as s:
        _wait(lambda: any(r.ok is not None for r in s.get(keys.weights("st"), timeout=1.0)), 120)
        for i, g in enumerate(garbage):  # on keys of their own: one id's burst beyond its credit is refused
            s.put(keys.rollouts("st", "x" if i == len(garbage) - 1 else f"g{i}"), g)
        actor = subprocess.run([sys.executable, "-m", "actors", "--run-id", "st", "--actor-id", "lag",
                                "--connect", endpoint, "--weights-every", "6"], capture_output=True, text=True,
                               env=ENV, timeout=600)
    out, _ = learner.communicate(timeout=120)
    assert learner.returncode == 0 and actor.returncode == 0, out + actor.stderr
    stats = _check_counting(tmp_path / "st")
    assert stats["rejected"] == {"garbled": len(garbage) - 1, "wrong_problem": 1}
    assert stats["dropped_stale"] > 0 and stats["accepted"] == 12
    assert out.count("rejected a rollout batch") == len(garbage)
    rows = _metrics(tmp_path / "st")
    assert int(rows[0]["dropped_batches"]) == stats["dropped_stale"] + len(garbage)
    assert 0 < float(rows[0]["importance"]) <= 1.0
    assert zenoh is not None and torch is not None
