"""The learner's limits at many actors: batches admitted per second and the weights' fan-out at
1, 2, 4, ... 32 actors on loopback Zenoh.

    python -m benchmarks.many_actors [--actors 1 2 4 8 16 32] [--seconds 20]

For each count N, a fresh learner process (a tiny model: d = 16, one encoder layer, 10 customers,
batches of 16; the exponential baseline, so batches carry no baseline rollouts; 1 torch thread)
and, in this process, N simulated actors: each its own Zenoh session, identity key, incarnation
and credit of one batch, sampling each batch from its own data seed under the newest weights it
received (as `python -m actors` does, the model shared because every actor holds the same
newest version). The learner checks every batch as it would any actor's (seal, data seed, routes
replayed, costs recomputed, the lag's likelihood recomputed) and trains on it.

Per N, over `--seconds` after a warm-up: batches acknowledged per second (trained on), the
fleet's busy share (its sampling time over the window: near 100 %, the actors were the limit, not
the learner), the learner's time per batch (from learner_stats.json: the intake's checks, the
likelihood recomputed for lagged batches, the update, the weights' publication) and its time
share (those times x the rate; they are wall times in several threads, so on a shared 2-core
machine the share passes 100 % once the learner is the limit), the publication per subscriber,
and the spread of each version's arrival across the N sessions. The machine is printed; the
figures are this machine's, side by side.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import torch
import zenoh

from common.config import config_from_dict
from common.machine import describe
from common.model.policy import AttentionModel
from common.vrp.generate import actor_data_seed, training_batch
from common.wire import keys
from common.wire.auth import ENV as SECRET_ENV
from common.wire.auth import RunAuth, new_secret
from common.wire.messages import AckMessage, RolloutBatch, WeightsMessage
from common.wire.protocol import ack_key
from common.wire.session import free_port, open_session
from common.wire.signing import strip_signature

RUN = "many"
TINY = ["--preset", "kool-cvrp20", "--batch-size", "16", "--set", "model.embed_dim=16", "--set", "model.ff_hidden=32",
        "--set", "model.encoder_layers=1", "--set", "model.classical_heads=2", "--set", "model.decoder_heads=2",
        "--set", "problem.num_customers=10", "--set", "train.baseline=exponential", "--set", "train.val_size=16",
        "--set", "train.max_policy_lag=8"]
WARMUP_S = 3.0


class Fleet:
    """N simulated actors of run RUN against the learner at `endpoint`, sealed by their own keys."""

    def __init__(self, n: int, endpoint: str, secret: str) -> None:
        self.run_auth = RunAuth.from_text(secret, "the run secret")
        self.ids = [f"a{i}" for i in range(n)]
        self.sessions = [open_session(connect=[endpoint]) for _ in self.ids]
        self.incarnation = 1
        self.acked = {a: -1 for a in self.ids}
        self.seq = {a: 0 for a in self.ids}
        self.lock = threading.Lock()
        self.arrivals: dict[int, list[float]] = {}  # version -> when each session got it
        self.newest: WeightsMessage | None = None
        self.policy: AttentionModel | None = None
        self.version = -1
        self.acks_in_window = 0
        self.window: tuple[float, float] | None = None
        self.subs = []
        for s in self.sessions:
            self.subs.append(s.declare_subscriber(keys.weights(RUN), self._on_weights))
        self.subs.append(self.sessions[0].declare_subscriber(keys.acks(RUN), self._on_acks))

    def _open(self, key: str, payload: bytes) -> bytes:
        return strip_signature(self.run_auth.open(key, payload))

    def _on_weights(self, sample: zenoh.Sample) -> None:
        try:
            msg = WeightsMessage.decode(self._open(keys.weights(RUN), sample.payload.to_bytes()))
        except Exception:
            return
        with self.lock:
            self.arrivals.setdefault(msg.version, []).append(time.monotonic())
            if self.newest is None or msg.version > self.newest.version:
                self.newest = msg

    def _on_acks(self, sample: zenoh.Sample) -> None:
        try:
            msg = AckMessage.decode(self._open(keys.acks(RUN), sample.payload.to_bytes()))
        except Exception:
            return
        now = time.monotonic()
        with self.lock:
            for a in self.ids:
                seq = msg.acks.get(ack_key(a, self.incarnation))
                if seq is not None and seq > self.acked[a]:
                    if self.window and self.window[0] <= now <= self.window[1]:
                        self.acks_in_window += seq - self.acked[a]
                    self.acked[a] = seq

    def join(self, timeout: float = 60.0) -> None:
        end = time.monotonic() + timeout
        while self.newest is None:
            key = keys.weights(RUN)
            for r in self.sessions[0].get(key, payload=self.run_auth.query_token(key), timeout=2.0):
                if r.ok is not None:
                    self.newest = WeightsMessage.decode(self._open(key, r.ok.payload.to_bytes()))
            if time.monotonic() > end:
                raise SystemExit("many_actors: no weights from the learner")

    def _load(self) -> None:
        with self.lock:
            msg = self.newest
        assert msg is not None
        if msg.version == self.version:
            return
        if self.policy is None:
            assert msg.config is not None
            self.cfg = config_from_dict(msg.config)
            self.policy = AttentionModel(self.cfg)
        self.policy.load_state_dict(msg.state)
        self.version = msg.version

    def run(self, seconds: float) -> float:
        """Send for WARMUP_S + `seconds`; the sampling time inside the measured window."""
        start = time.monotonic()
        self.window = (start + WARMUP_S, start + WARMUP_S + seconds)
        busy = 0.0
        gen = torch.Generator().manual_seed(0)
        while time.monotonic() < self.window[1]:
            idle = True
            for i, a in enumerate(self.ids):
                with self.lock:
                    free = self.seq[a] - self.acked[a] - 1 < 1
                if not free:
                    continue
                idle = False
                t0 = time.monotonic()
                self._load()
                assert self.policy is not None
                seq = self.seq[a]
                seed = actor_data_seed(self.cfg.train.seed, a, self.incarnation, seq)
                inst = training_batch(self.cfg, seed)
                with torch.no_grad():
                    roll = self.policy.train().decode(inst, "sample", gen)
                batch = RolloutBatch(a, self.incarnation, seq, self.version, None, inst, roll.actions, roll.cost,
                                     roll.log_likelihood, None, seed)
                key = keys.rollouts(RUN, a)
                self.sessions[i].put(key, self.run_auth.for_identity(a).seal(key, batch.encode()))
                self.seq[a] = seq + 1
                t1 = time.monotonic()
                if self.window[0] <= t0 <= self.window[1]:
                    busy += t1 - t0
            if idle:
                time.sleep(0.0005)
        return busy

    def close(self) -> None:
        for sub in self.subs:
            sub.undeclare()
        for s in self.sessions:
            s.close()


def measure(n: int, seconds: float, tmp: Path) -> dict[str, float]:
    port = free_port()
    secret = new_secret()
    env = {**os.environ, "PYTHONUNBUFFERED": "1", SECRET_ENV: secret}
    learner = subprocess.Popen([sys.executable, "-m", "learner", "--run-id", RUN, "--runs-dir", str(tmp / str(n)),
                                "--listen", f"tcp/127.0.0.1:{port}", "--epochs", "1", "--batches", "1000000",
                                "--threads", "1", *TINY], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    fleet = None
    try:
        time.sleep(2.0)
        fleet = Fleet(n, f"tcp/127.0.0.1:{port}", secret)
        fleet.join()
        busy = fleet.run(seconds)
        acked = fleet.acks_in_window
        spreads = [max(t) - min(t) for v, t in fleet.arrivals.items() if len(t) == n and n > 1]
    finally:
        learner.send_signal(signal.SIGTERM)
        learner.wait(120)
        if fleet is not None:
            fleet.close()
    stats = json.loads((tmp / str(n) / RUN / "learner_stats.json").read_text())
    timing, accepted = stats["timing"], max(1, int(stats["accepted"]))
    per = {"intake_ms": 1e3 * stats["intake_s"] / max(1, int(stats["intake_calls"])),
           "recompute_ms": 1e3 * stats["likelihood_s"] / accepted,
           "update_ms": 1e3 * timing.get("update_s", 0.0) / accepted,
           "publish_ms": 1e3 * timing.get("publish_s", 0.0) / accepted}
    return {"actors": n, "batches_per_s": acked / seconds, "fleet_busy_pct": 100 * busy / seconds, **per,
            "learner_busy_pct": 0.1 * sum(per.values()) * acked / seconds,
            "publish_ms_per_subscriber": 1e3 * timing.get("publish_s", 0.0) / accepted / n,
            "arrival_spread_ms": 1e3 * statistics.median(spreads) if spreads else 0.0,
            "rejected": sum(stats["rejected"].values()), "stale": int(stats.get("dropped_stale", 0))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--actors", type=int, nargs="+", default=[1, 2, 4, 8, 16, 32])
    ap.add_argument("--seconds", type=float, default=20.0)
    args = ap.parse_args(argv)
    if not args.seconds > 0 or min(args.actors) < 1:
        print("many_actors.py: --seconds must be > 0 and every --actors count >= 1", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    print(describe())
    print("| actors | batches/s trained | fleet busy | learner time share | intake ms | lag recompute ms | update ms | "
          "publish ms | publish ms per subscriber | arrival spread ms (median) | rejected | stale |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    with tempfile.TemporaryDirectory() as d:
        for n in args.actors:
            r = measure(n, args.seconds, Path(d))
            print(f"| {n} | {r['batches_per_s']:.1f} | {r['fleet_busy_pct']:.0f} % | {r['learner_busy_pct']:.0f} % | "
                  f"{r['intake_ms']:.2f} | {r['recompute_ms']:.2f} | {r['update_ms']:.1f} | {r['publish_ms']:.2f} | "
                  f"{r['publish_ms_per_subscriber']:.3f} | {r['arrival_spread_ms']:.1f} | {r['rejected']} | "
                  f"{r['stale']} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
