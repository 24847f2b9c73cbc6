"""QPU gateway figures: packing utilisation, calls per episode, circuits/s per backend.

    python -m benchmarks.gateway_throughput [--shots 500]

- Packing on Aspen-8 (the shared ISA) and on an 84-qubit square lattice (7 x 12, Ankaa-like):
  placements per layout, qubits used, the bound, whether optimal, and the packer's time.
- Calls for the paper's hardware episode (5 nodes, 3 layers x 6 heads) per layout, from the
  circuit counts and the packing (one call = one program on the chip).
- Circuits/s of each backend on one layer's jobs (6 heads, 5 nodes), in process (no Zenoh),
  noiseless and with noise (readout 2 % / 5 %, symmetrised, 1 % depolarising per 2-qubit gate):
  `sampled` (batched over circuits from the templates), `sampled per slot` (the former path: native
  programs built and simulated slot by slot, kept for calibration and as the reference) and
  pyquil's PyQVM, which re-runs the program per shot and is timed on one head and one node at
  100 shots; and `sampled chip-gates` (`Noise(chip=True, gates=True)`: each circuit compiled to
  Aspen-8's native gates and simulated as a density matrix with every gate's calibrated channel,
  qpu_gateway/density.py), noisy only. `--backends` picks some of them.
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import replace

import torch

from common.machine import describe
from common.wire.messages import QpuJob
from qpu_gateway.backends import Noise, make_backend
from qpu_gateway.core import Gateway
from qpu_gateway.jobs import expand
from qpu_gateway.packing import pack
from qpu_gateway.topology import Chip, load_chip

BACKENDS = ("sampled per slot", "sampled", "pyquil", "sampled chip-gates")


def backend_rates(chip: Chip, layer: dict[str, QpuJob], shots: int,
                  names: tuple[str, ...] = BACKENDS) -> dict[tuple[str, str, bool], float]:
    """circuits/s of each backend and layout, noiseless and noisy (printed as they come)."""
    print(f"circuits/s per backend (one layer's job, {shots} shots, Aspen-8, in process, median of 5):")
    noisy = Noise(p01=0.02, p10=0.05, depolarizing=0.01, symmetrize=True)
    gates = Noise(chip=True, gates=True)
    rates: dict[tuple[str, str, bool], float] = {}
    for name in names:
        for lay in ("line6", "factorized"):
            for noise in {"pyquil": (False,), "sampled chip-gates": (True,)}.get(name, (False, True)):
                job = layer[lay]
                if name == "pyquil":
                    job = QpuJob("b", lay, "QK", 100, 1e9, job.keys[:1, :1], job.queries[:1, :1])
                if name == "sampled chip-gates":
                    backend = make_backend("sampled", gates)
                else:
                    backend = make_backend("sampled" if name != "pyquil" else "pyquil", noisy if noise else None)
                if name == "sampled per slot":  # the former path: native programs built, slot by slot
                    backend.simulates = False
                gw = Gateway(chip, backend)
                gw.packing(lay)
                times = []
                for rep in range(1 if name == "pyquil" else 5):
                    t0 = time.perf_counter()
                    p = gw.submit(replace(job, job_id=f"b{rep}"))  # a new id each time: the same one is a replay
                    gw.process_pending()
                    times.append(time.perf_counter() - t0)
                    assert p.reply is not None and p.reply.ok, p.reply
                dt = statistics.median(times)
                done = p.reply.stats["circuits"]
                rates[name, lay, noise] = done / dt
                print(f"  {name:16s} {lay:10s} {'noisy' if noise else 'exact':5s}: {done} circuits x {job.shots} shots "
                      f"in {dt:.3f} s = {done / dt:8.1f} circuits/s ({done * job.shots / dt:,.0f} shots/s)")
    return rates


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shots", type=int, default=500)
    ap.add_argument("--backends", default=",".join(BACKENDS),
                    help=f"comma-separated, of: {', '.join(BACKENDS)}")
    args = ap.parse_args(argv)
    names = tuple(n.strip() for n in args.backends.split(",") if n.strip())
    if not names or any(n not in BACKENDS for n in names):
        ap.error(f"--backends: each of {', '.join(BACKENDS)}")
    torch.set_num_threads(1)
    print(describe(), flush=True)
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
    layer = {lay: QpuJob("b", lay, "QK", args.shots, 1e9, torch.rand(6, 5, 3, generator=g) * 6 - 3,
                         torch.rand(6, 5, 3, generator=g) * 6 - 3) for lay in ("line6", "4q", "factorized")}
    for lay, job in layer.items():
        runs = len(expand(0, job))
        per = pack(chip, lay).count
        for rounds in (1, 2):
            calls = 3 * -(-runs // (per * rounds))
            print(f"  {lay:10s}: {3 * runs} circuit runs, {per} placements x {rounds} round(s) per call: {calls} calls")
    rates = backend_rates(chip, layer, args.shots, names)
    for lay in ("line6", "factorized"):
        for noise in (False, True):
            if ("sampled", lay, noise) not in rates or ("sampled per slot", lay, noise) not in rates:
                continue
            print(f"  batched over per slot, {lay}, {'noisy' if noise else 'noiseless'}: "
                  f"{rates['sampled', lay, noise] / rates['sampled per slot', lay, noise]:.0f}x")
    job = layer["line6"]
    gw = Gateway(chip, make_backend("exact"))
    t0 = time.perf_counter()
    for rep in range(20):
        gw.submit(replace(job, job_id=f"x{rep}"))
        gw.process_pending()
    dt = (time.perf_counter() - t0) / 20
    print(f"  exact    (closed form): one layer (6 heads x 25 pairs) in {1e3 * dt:.2f} ms")


if __name__ == "__main__":
    main()
