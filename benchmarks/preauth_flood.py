"""The learner's memory under a flood from peers without the run secret.

A learner (small Kool model, batch 64) and one genuine actor run as processes with a run secret on
127.0.0.1; then peers without the secret put `--payloads` payloads of `--mib` MiB of random bytes
on actors' rollout keys from `--sessions` sessions (more sessions than the learner accepts, 256,
are refused by Zenoh). The learner's resident memory (VmRSS, sampled every 50 ms) is printed
before, at its peak during and after the flood, with the learner's version before and after
(genuine batches keep arriving) and its rejection counters.

    python -m benchmarks.preauth_flood [--payloads 48] [--mib 32] [--sessions 64] [--quiet 20]

Prints the machine, then JSON lines; the last starts with RESULT.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import zenoh

from common.machine import describe, machine_info
from common.wire import keys
from common.wire.auth import ENV as SECRET_ENV
from common.wire.auth import RunAuth, new_secret
from common.wire.messages import WeightsMessage
from common.wire.session import free_port, open_session

ROOT = Path(__file__).resolve().parent.parent

SMALL = ["--preset", "kool-cvrp20", "--batch-size", "64", "--set", "model.embed_dim=32", "--set", "model.ff_hidden=64",
         "--set", "model.encoder_layers=2", "--set", "train.val_size=64", "--set", "train.ttest_size=64"]
RUN = "flood"


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def version(s, auth: RunAuth) -> int:
    key = keys.weights(RUN)
    for r in s.get(key, payload=auth.query_token(key), timeout=5.0):
        if r.ok is not None:
            return WeightsMessage.peek(RunAuth.unverified_body(r.ok.payload.to_bytes()))[1]
    return -1


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--payloads", type=int, default=48)
    ap.add_argument("--mib", type=int, default=32)
    ap.add_argument("--sessions", type=int, default=64)
    ap.add_argument("--quiet", type=float, default=20.0, help="seconds of the control span before the flood")
    args = ap.parse_args(argv)
    print(describe())
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)  # each session holds a few descriptors
    resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
    secret = new_secret()
    auth = RunAuth(bytes.fromhex(secret))
    env = {**os.environ, SECRET_ENV: secret, "PYTHONUNBUFFERED": "1"}
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    tmp = Path(tempfile.mkdtemp(prefix="flood-"))
    learner = subprocess.Popen([sys.executable, "-m", "learner", "--run-id", RUN, "--runs-dir", str(tmp), "--listen",
                                endpoint, "--epochs", "1", "--batches", "1000000", *SMALL],
                               stdout=(tmp / "learner.log").open("w"), stderr=subprocess.STDOUT, env=env, cwd=ROOT)
    actor = subprocess.Popen([sys.executable, "-m", "actors", "--run-id", RUN, "--actor-id", "a0", "--connect",
                              endpoint], stdout=(tmp / "a0.log").open("w"), stderr=subprocess.STDOUT, env=env, cwd=ROOT)
    samples: list[float] = []
    stop = threading.Event()

    def sample() -> None:
        while not stop.is_set():
            samples.append(rss_mb(learner.pid))
            time.sleep(0.05)

    try:
        with open_session(connect=[endpoint]) as s:
            while version(s, auth) < 20:  # warmed up: batches flowing
                time.sleep(0.5)
            quiet0, vq = rss_mb(learner.pid), version(s, auth)
            time.sleep(args.quiet)  # the control: the learner's own drift over a span without a flood
            before_rss, v0 = rss_mb(learner.pid), version(s, auth)
            threading.Thread(target=sample, daemon=True).start()
            t0 = time.perf_counter()
            garbage = os.urandom(args.mib << 20)
            sessions, refused = [], 0
            for _ in range(args.sessions):
                try:
                    sessions.append(open_session(connect=[endpoint]).__enter__())
                except Exception:
                    refused += 1
            for i in range(args.payloads):
                peer = sessions[i % len(sessions)] if sessions else s
                peer.put(keys.rollouts(RUN, f"x{i % 8}"), garbage,
                         congestion_control=zenoh.CongestionControl.BLOCK)  # delivered, not dropped on the way
            flood_s = time.perf_counter() - t0
            time.sleep(3.0)
            for peer in sessions:
                try:
                    peer.close()
                except Exception:
                    pass
            time.sleep(2.0)
            stop.set()
            after_rss, v1 = rss_mb(learner.pid), version(s, auth)
    finally:
        for p in (actor, learner):
            p.terminate()
        for p in (actor, learner):
            try:
                p.wait(timeout=60)
            except subprocess.TimeoutExpired:
                p.kill()
    stats = json.loads((tmp / RUN / "learner_stats.json").read_text()) if (tmp / RUN / "learner_stats.json").exists() \
        else {}
    res = {"quiet_s": args.quiet, "rss_drift_without_flood_mb": before_rss - quiet0, "versions_without_flood": v0 - vq,
           "payloads": args.payloads, "mib": args.mib, "flood_mb": args.payloads * args.mib * 1.048576,
           "sessions_asked": args.sessions,
           "sessions_opened": len(sessions), "sessions_refused_at_open": refused, "flood_s": flood_s,
           "rss_before_mb": before_rss, "rss_peak_mb": max(samples, default=float("nan")), "rss_after_mb": after_rss,
           "version_before": v0, "version_after": v1, "rejected": stats.get("rejected"), "machine": machine_info()}
    print("RESULT " + json.dumps(res))


if __name__ == "__main__":
    main()
