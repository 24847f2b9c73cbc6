"""Weight publication latency over loopback Zenoh, to 1 and 2 subscriber processes.

    python -m benchmarks.weights_latency [--preset kool-cvrp20] [--versions 30] [--subscribers 1 2]

The publisher (the learner's code path: `WeightsMessage.encode` + `session.put`) publishes
`--versions` versions, one every 100 ms; each subscriber is its own process with its own Zenoh
session (an actor's code path: decode, then `load_state_dict` into a model). Per version it
records, on the same clock: encode done, put returned, payload received, weights loaded. Prints
the median and 90th percentile of each stage and of the end-to-end latency.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

from common.config import load_config
from common.model.policy import AttentionModel
from common.wire.messages import WeightsMessage
from common.wire.session import free_port, open_session

KEY = "qroute/bench/weights"


def subscriber(endpoint: str, preset: str, versions: int, out: str) -> None:
    torch.set_num_threads(1)
    model = AttentionModel(load_config(preset))
    got: dict[int, tuple[float, float]] = {}
    inbox: list[tuple[float, bytes]] = []
    with open_session(connect=[endpoint]) as s:
        sub = s.declare_subscriber(KEY, lambda m: inbox.append((time.time(), m.payload.to_bytes())))
        print("ready", flush=True)
        end = time.monotonic() + 60
        while len(got) < versions and time.monotonic() < end:
            while inbox:
                t_recv, payload = inbox.pop(0)
                msg = WeightsMessage.decode(payload)
                model.load_state_dict(msg.state)
                got[msg.version] = (t_recv, time.time())
            time.sleep(0.0005)
        sub.undeclare()
    Path(out).write_text(json.dumps({str(k): v for k, v in got.items()}))


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def run(preset: str, versions: int, n_subs: int, tmp: Path) -> dict[str, float]:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    cfg = load_config(preset)
    model = AttentionModel(cfg)
    with open_session(listen=[endpoint]) as s:
        procs = [subprocess.Popen([sys.executable, __file__, "--subscriber", endpoint, "--preset", preset,
                                   "--versions", str(versions), "--out", str(tmp / f"sub{i}.json")],
                                  stdout=subprocess.PIPE, text=True) for i in range(n_subs)]
        for p in procs:
            assert p.stdout is not None and p.stdout.readline().strip() == "ready"
        time.sleep(1.0)  # let the subscriptions propagate
        sent: dict[int, tuple[float, float, float]] = {}
        size = 0
        for v in range(versions):
            t0 = time.time()
            payload = WeightsMessage("policy", v, cfg.model_hash(), 0, dict(model.state_dict()), True,
                                     cfg.to_dict()).encode()
            t1 = time.time()
            s.put(KEY, payload)
            sent[v] = (t0, t1, time.time())
            size = len(payload)
            time.sleep(0.1)
        for p in procs:
            p.wait(timeout=120)
    stages: dict[str, list[float]] = {"encode": [], "put": [], "transfer": [], "decode+load": [], "end-to-end": []}
    for i in range(n_subs):
        got = {int(k): v for k, v in json.loads((tmp / f"sub{i}.json").read_text()).items()}
        for v, (t_recv, t_loaded) in got.items():
            t0, t1, t2 = sent[v]
            stages["encode"].append(t1 - t0)
            stages["put"].append(t2 - t1)
            stages["transfer"].append(t_recv - t1)
            stages["decode+load"].append(t_loaded - t_recv)
            stages["end-to-end"].append(t_loaded - t0)
    received = len(stages["end-to-end"])
    print(f"{preset}: {size / 1e6:.2f} MB payload, {n_subs} subscriber(s), {received}/{versions * n_subs} received")
    for name, xs in stages.items():
        if xs:
            print(f"  {name:12s} median {1e3 * statistics.median(xs):7.2f} ms   p90 {1e3 * pct(xs, 0.9):7.2f} ms")
    return {k: statistics.median(v) for k, v in stages.items() if v}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="kool-cvrp20")
    ap.add_argument("--versions", type=int, default=30)
    ap.add_argument("--subscribers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--subscriber", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--out", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.subscriber:
        subscriber(args.subscriber, args.preset, args.versions, args.out)
        return
    torch.set_num_threads(1)
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        for n in args.subscribers:
            run(args.preset, args.versions, n, Path(d))


if __name__ == "__main__":
    main()
