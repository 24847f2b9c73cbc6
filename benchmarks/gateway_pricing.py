"""What a gateway job costs: per circuit and per shot, on the sampled backend.

The gateway prices a job at circuits x (CIRCUIT_SHOTS + shots) shot-equivalents
(qpu_gateway/service.py). This measures the two terms: paper-sized jobs (4 heads, 21 nodes, line6,
QK) at several shot counts run through `Gateway.process` (expansion, packing, simulation, shots,
estimates), timed, and the time per circuit fitted as a + b x shots by least squares. a / b is
what one circuit costs in shots; the peak Python memory of a batch (tracemalloc) is printed too.

    python -m benchmarks.gateway_pricing [--shots 1,100,500,2000] [--reps 3] [--threads 1]

Prints the machine, then JSON lines; the last starts with RESULT.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
import tracemalloc

import numpy as np
import torch

from common.machine import describe, machine_info
from common.threads import set_threads
from common.wire.messages import QpuJob
from qpu_gateway.admission import CIRCUIT_SHOTS
from qpu_gateway.backends import make_backend
from qpu_gateway.core import Gateway, GatewayOptions
from qpu_gateway.jobs import circuit_count
from qpu_gateway.topology import load_chip


def job(shots: int, k: int) -> QpuJob:
    g = torch.Generator().manual_seed(k)
    return QpuJob(f"j{shots}-{k}", "line6", "QK", shots, 1e7, torch.rand(4, 21, 3, generator=g) * 6 - 3,
                  torch.rand(4, 21, 3, generator=g) * 6 - 3, f"c{k}")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shots", default="1,100,500,2000")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    set_threads(args.threads)
    print(describe())
    gw = Gateway(load_chip("aspen-8"), make_backend("sampled", seed=0),
                 GatewayOptions(max_job_work=10 ** 12, max_pending_work=10 ** 13))
    xs, ys, n = [], [], 0
    for shots in (int(s) for s in args.shots.split(",")):
        times, peak = [], 0
        for _ in range(args.reps):
            n += 1
            pend = [gw.submit(job(shots, n))]
            tracemalloc.start()
            t0 = time.perf_counter()
            gw.process_pending()
            times.append(time.perf_counter() - t0)
            peak = max(peak, tracemalloc.get_traced_memory()[1])
            tracemalloc.stop()
            assert all(p.reply is not None and p.reply.ok for p in pend)
        circuits = circuit_count(job(shots, 0))
        per = statistics.median(times) / circuits
        xs.append(shots)
        ys.append(per)
        print(json.dumps({"shots": shots, "circuits": circuits, "us_per_circuit": 1e6 * per,
                          "peak_mb": peak / 1e6}))
    b, c = np.polyfit(np.array(xs, float), np.array(ys), 1)  # per circuit: c + b x shots
    res = {"us_per_circuit": 1e6 * c, "us_per_shot": 1e6 * b, "circuit_in_shots": c / b if b > 0 else None,
           "priced_circuit_in_shots": CIRCUIT_SHOTS, "machine": machine_info()}
    print("RESULT " + json.dumps(res))


if __name__ == "__main__":
    main()
