"""QPU gateway figures: packing utilisation, calls per episode, circuits/s per backend.

    python benchmarks/gateway_throughput.py [--shots 500]

- Packing on Aspen-8 (the shared ISA) and on an 84-qubit square lattice (7 x 12, Ankaa-like):
  placements per layout, qubits used, the bound, whether optimal, and the packer's time.
- Calls for the paper's hardware episode (5 nodes, 3 layers x 6 heads) per layout, from the
  circuit counts and the packing (one call = one program on the chip).
- Circuits/s of each backend on one layer's jobs (6 heads, 5 nodes), in process (no Zenoh),
  including compilation to native gates; PyQVM re-runs the program per shot, so it is timed on
  one head and one node at 100 shots.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from common.wire.messages import QpuJob  # noqa: E402
from qpu_gateway.backends import make_backend  # noqa: E402
from qpu_gateway.jobs import expand  # noqa: E402
from qpu_gateway.packing import pack  # noqa: E402
from qpu_gateway.service import Gateway  # noqa: E402
from qpu_gateway.topology import load_chip  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shots", type=int, default=500)
    a = ap.parse_args()
    torch.set_num_threads(1)
    print("packing:")
    for chip_name in ("aspen-8", "square:7x12"):
        chip = load_chip(chip_name)
        for layout in ("line6", "4q", "factorized"):
            t0 = time.perf_counter()
            pk = pack(chip, layout)
            print(f"  {pk.describe()}; utilisation {pk.utilisation:.0%}; {time.perf_counter() - t0:.2f} s")
    print("calls for the paper's episode (3 layers x 6 heads, 5 nodes):")
    chip = load_chip("aspen-8")
    g = torch.Generator().manual_seed(0)
    layer = {lay: QpuJob("b", lay, "QK", a.shots, 1e9, torch.rand(6, 5, 3, generator=g) * 6 - 3,
                         torch.rand(6, 5, 3, generator=g) * 6 - 3) for lay in ("line6", "4q", "factorized")}
    for lay, job in layer.items():
        runs = len(expand(0, job))
        per = pack(chip, lay).count
        for rounds in (1, 2):
            calls = 3 * -(-runs // (per * rounds))
            print(f"  {lay:10s}: {3 * runs} circuit runs, {per} placements x {rounds} round(s) per call: {calls} calls")
    print(f"circuits/s per backend (one layer's job, {a.shots} shots, Aspen-8, in process):")
    for name in ("sampled", "pyquil"):
        for lay in ("line6", "factorized"):
            job = layer[lay]
            if name == "pyquil":
                job = QpuJob("b", lay, "QK", 100, 1e9, job.keys[:1, :1], job.queries[:1, :1])
            gw = Gateway(chip, make_backend(name))
            gw.packing(lay)
            t0 = time.perf_counter()
            p = gw.submit(job)
            gw.process([gw._queue.get()])
            dt = time.perf_counter() - t0
            assert p.reply is not None and p.reply.ok, p.reply
            done = p.reply.stats["circuits"]
            print(f"  {name:8s} {lay:10s}: {done} circuits x {job.shots} shots in {dt:.2f} s = "
                  f"{done / dt:7.1f} circuits/s ({done * job.shots / dt:,.0f} shots/s)")
    job = layer["line6"]
    gw = Gateway(chip, make_backend("exact"))
    t0 = time.perf_counter()
    for _ in range(20):
        p = gw.submit(job)
        gw.process([gw._queue.get()])
    dt = (time.perf_counter() - t0) / 20
    print(f"  exact    (closed form): one layer (6 heads x 25 pairs) in {1e3 * dt:.2f} ms")


if __name__ == "__main__":
    main()
