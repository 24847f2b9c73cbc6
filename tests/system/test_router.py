"""A router topology over loopback TLS: a Zenoh router (common/wire/router.py) with mutual TLS and
the shipped access-control template, a learner and two actors joining it in client mode (as the
multi-host recipe in docs/usage.md starts them); every batch counted once, and a client with a
certificate the CA signed that puts on another actor's rollout key gets nothing through the
router's ACL to the learner. Then `launch.local --router` runs the same topology on plain
loopback, started and supervised by the launcher."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

from common.wire import keys
from common.wire.auth import ENV as SECRET_ENV
from common.wire.auth import new_secret
from common.wire.pki import make_pki
from common.wire.session import Tls, free_port, open_session
from supervision.children import pids_matching
from tests.helpers import ENV, ROOT, SMALL, launch_run, metrics, wait_for

ACL = ROOT / "docs" / "zenoh" / "acl.json5"
BATCHES = 8


def test_a_run_through_a_router_over_mutual_tls_counts_every_batch_once(tmp_path: Path) -> None:
    pki = tmp_path / "pki"
    make_pki(pki, ["router", "learner", "a0", "a1"])
    ep = f"tls/127.0.0.1:{free_port()}"
    env = {**ENV, SECRET_ENV: new_secret()}

    def certs(name: str) -> list[str]:
        return ["--tls-ca", str(pki / "ca.pem"), "--tls-cert", str(pki / f"{name}.pem"), "--tls-key",
                str(pki / f"{name}.key")]

    def client(name: str) -> list[str]:  # a role joining the router: client mode, its own certificate
        return ["--mode", "client", "--connect", ep, *certs(name)]

    router = subprocess.Popen([sys.executable, "-m", "common.wire.router", "--listen", ep, *certs("router"), "--acl",
                               str(ACL)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    procs = [router]
    try:
        assert "listening on" in (router.stdout.readline() if router.stdout else "")
        learner = subprocess.Popen([sys.executable, "-m", "learner", "--run-id", "via", "--runs-dir", str(tmp_path),
                                    "--epochs", "1", "--batches", str(BATCHES), *SMALL, *client("learner")],
                                   stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        procs.append(learner)
        tls = Tls(str(pki / "ca.pem"), str(pki / "a1.pem"), str(pki / "a1.key"))
        with open_session(connect=[ep], mode="client", tls=tls) as rogue:
            # a1's certificate on a0's rollout key: refused at the router (the ACL's from-a1 rule)
            for _ in range(5):
                rogue.put(keys.rollouts("via", "a0"), b"not a0")
                time.sleep(0.2)
            actors = [subprocess.Popen([sys.executable, "-m", "actors", "--run-id", "via", "--actor-id", a,
                                        "--stats", str(tmp_path / f"{a}.json"), *client(a)],
                                       stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
                      for a in ("a0", "a1")]
            procs += actors
            outs = [a.communicate(timeout=600)[0] for a in actors]
            assert all(a.returncode == 0 for a in actors), outs
        out, _ = learner.communicate(timeout=120)
        assert learner.returncode == 0, out
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
                p.wait(30)
    stats = json.loads((tmp_path / "via" / "learner_stats.json").read_text())
    assert stats["accepted"] == BATCHES and stats["rejected"] == {}, stats  # the rogue's puts never arrived
    assert stats["duplicates"] == 0
    assert sum(json.loads((tmp_path / f"{a}.json").read_text())["sent"] for a in ("a0", "a1")) >= BATCHES


def test_launch_local_runs_the_roles_through_a_router(tmp_path: Path) -> None:
    p = launch_run(tmp_path, "routed", "--actors", "2", "--router", "--epochs", "1", "--batches", str(BATCHES),
                   *SMALL, "--no-rerun")
    out, _ = p.communicate(timeout=600)
    assert p.returncode == 0, out
    assert "router on tcp/127.0.0.1:" in out, out
    stats = json.loads((tmp_path / "routed" / "learner_stats.json").read_text())
    assert stats["accepted"] == BATCHES and stats["rejected"] == {} and stats["duplicates"] == 0
    assert [int(r["epoch"]) for r in metrics(tmp_path / "routed")] == [0]
    log = (tmp_path / "routed" / "logs" / "learner.log").read_text()
    assert "--mode client" in log and "--listen" not in log.split("\n")[0]
    wait_for(lambda: not pids_matching("--run-id routed"), 30.0)  # no role left behind
