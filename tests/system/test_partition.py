"""A partition and its healing, with real processes on real Zenoh: an actor reaches the learner only
through a fault relay on 127.0.0.1 (supervision/link_faults.py), which the test cuts (every
connection closed, new ones refused) or turns into a black hole (connections kept, nothing passes:
a half-open link only Zenoh's 10 s lease finds) for 15 s, and then heals.

What each side does, as stated in actors/worker.py and learner/distributed.py: the learner counts
the actor gone when its token lapses and trains on when it is back; the actor keeps its weights,
sends nothing while the learner is out of reach, asks again every few seconds, and when the link
heals resends what the learner has not acknowledged and carries on; the run finishes with every
batch trained on once, and the actor stops on the learner's final word."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from common.wire.auth import ENV as SECRET_ENV
from common.wire.auth import new_secret
from common.wire.session import free_port
from supervision.link_faults import FaultyLink
from tests.helpers import ENV, SMALL, held, wait_for

BATCHES = 40
PARTITION_S = 15.0  # beyond Zenoh's 10 s lease: a half-open link is found out too


def progress(run_dir: Path) -> int:
    try:
        return int(json.loads((run_dir / "progress.json").read_text()).get("batches_done", 0))
    except (OSError, ValueError, TypeError, AttributeError):
        return 0


@pytest.mark.parametrize("fault", ["cut", "blackhole"])
def test_an_actor_cut_off_for_fifteen_seconds_waits_resumes_and_nothing_is_lost(tmp_path: Path, fault: str) -> None:
    port = free_port()
    env = {**ENV, SECRET_ENV: new_secret()}
    learner_log, actor_log = tmp_path / "learner.log", tmp_path / "a0.log"
    with learner_log.open("w") as lf:
        learner = subprocess.Popen([sys.executable, "-m", "learner", "--run-id", "cut", "--runs-dir", str(tmp_path),
                                    "--listen", f"tcp/127.0.0.1:{port}", "--epochs", "1", "--batches", str(BATCHES),
                                    *SMALL], stdout=lf, stderr=subprocess.STDOUT, env=env)
    link = FaultyLink(port).start()
    actor = None
    try:
        with actor_log.open("w") as af:
            actor = subprocess.Popen([sys.executable, "-m", "actors", "--run-id", "cut", "--actor-id", "a0",
                                      "--connect", link.endpoint, "--stats", str(tmp_path / "a0.json")],
                                     stdout=af, stderr=subprocess.STDOUT, env=env)
        run_dir = tmp_path / "cut"
        wait_for(lambda: progress(run_dir) >= 1, 300)  # the first batch (the heartbeat then waits 2 s)
        with held(actor.pid):  # so that the run cannot end before the fault, however fast the machine
            getattr(link, fault)()
        time.sleep(PARTITION_S)
        before = progress(run_dir)
        assert actor.poll() is None, actor_log.read_text()  # it waits for the learner; it did not give up
        assert learner.poll() is None, learner_log.read_text()
        assert before < BATCHES  # the learner could not finish without the actor
        link.heal()
        assert actor.wait(timeout=600) == 0, actor_log.read_text()
        assert learner.wait(timeout=120) == 0, learner_log.read_text()
    finally:
        link.close()
        for p in (learner, actor):
            if p is not None and p.poll() is None:
                p.kill()
    said, heard = learner_log.read_text(), actor_log.read_text()
    assert "actor a0 left (0 alive)" in said and said.count("actor a0 joined") == 2, said
    assert "the learner is out of reach" in heard and "again: carrying on" in heard, heard
    assert "the learner's final word" in heard, heard
    stats = json.loads((run_dir / "learner_stats.json").read_text())
    assert stats["accepted"] == BATCHES == stats["version"] and stats["rejected"] == {}, stats
    mine = json.loads((tmp_path / "a0.json").read_text())
    (seen,) = [v for k, v in stats["seen"].items() if k.startswith("a0:")]
    assert len(seen) == len(set(seen)) and set(seen) <= set(range(mine["sent"]))
    missing = set(range(mine["sent"])) - set(seen)
    assert all(q > max(seen) for q in missing), missing  # none lost: only the last ones, sent as the run ended
    if fault == "cut":
        assert link.counters.refused >= 1  # the actor tried to reconnect during the cut
    else:
        assert link.counters.dropped > 0 and link.counters.accepted >= 2  # bytes lost, then a new connection


def test_an_actor_gives_up_after_its_learner_timeout(tmp_path: Path) -> None:
    """A partition that never heals: the actor stops by itself after --learner-timeout (exit 0, said
    in its log), having sent nothing while it waited."""
    port = free_port()
    env = {**ENV, SECRET_ENV: new_secret()}
    learner = subprocess.Popen([sys.executable, "-m", "learner", "--run-id", "gone", "--runs-dir", str(tmp_path),
                                "--listen", f"tcp/127.0.0.1:{port}", "--epochs", "1", "--batches", str(BATCHES),
                                *SMALL], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    link = FaultyLink(port).start()
    try:
        actor = subprocess.Popen([sys.executable, "-m", "actors", "--run-id", "gone", "--actor-id", "a0", "--connect",
                                  link.endpoint, "--learner-timeout", "5", "--stats", str(tmp_path / "a0.json")],
                                 stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        wait_for(lambda: progress(tmp_path / "gone") >= 1, 300)
        with held(actor.pid):
            link.cut()
        out, _ = actor.communicate(timeout=120)
        assert actor.returncode == 0, out
        assert "the learner is out of reach" in out and "no learner for" in out, out
        assert link.counters.bytes_up > 0
    finally:
        link.close()
        learner.kill()
        learner.wait(30)
