"""How much each expectation value shrinks under the chip's noise: gate by gate (qpu_gateway/density.py)
against the folded channel (qpu_gateway/fidelity.py), per placement (issue 42, item 3).

    python -m experiments.noise_shrink [--chip aspen-8] [--layout line6] [--circuits 40] [--seed 0] [--all]

For each placement the packer uses (`--all`: every placement of the layout on the chip), random
angles for `--circuits` circuits in each measurement basis (X, Y, Z); for every parity the
estimators read (the spin-spin terms, `PAIR_COLUMNS`), the noiseless value e and the noisy one
e' before readout; the shrink factor is the least-squares slope of e' on e over the circuits
(e' = s e; the folded channel gives every term s = keep, the product of every gate's keep), and
the residual says how far gate-by-gate noise is from a pure shrink. Readout flips are left out
(they shrink a parity by prod (1 - p01 - p10) whatever the circuit, and symmetrised mitigation
undoes that part in both models). Prints one row per placement: the folded keep, the
gate-by-gate shrink of each term (min, mean, max over terms and bases) and the largest residual.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from common.machine import describe


def parity(p: np.ndarray, cols: tuple[int, ...], k: int) -> np.ndarray:
    """<prod_{c in cols} Z_c> [C] of outcome probabilities p [C, 2^k] (column 0 the most significant bit)."""
    idx = np.arange(2**k)
    bits = np.stack([(idx >> (k - 1 - c)) & 1 for c in cols]).sum(0) % 2
    return p @ (1.0 - 2.0 * bits)


def shrink_rows(chip_name: str, layout: str, circuits: int, seed: int, every: bool) -> list[dict]:
    from common.quantum.circuits import program_from, template
    from qpu_gateway.density import probabilities
    from qpu_gateway.fidelity import chip_noise, template_native_ops
    from qpu_gateway.jobs import PAIR_COLUMNS
    from qpu_gateway.native import compile_native
    from qpu_gateway.packing import pack, placements
    from qpu_gateway.topology import load_chip

    chip = load_chip(chip_name)
    found = placements(chip, layout) if every else pack(chip, layout).placements
    rng = np.random.default_rng(seed)
    k = len(found[0])
    rows = []
    for placement in found:
        slopes, residuals = [], []
        keep = None
        for basis in "XYZ":
            progs = [program_from(template(layout, "QK", basis), {r: rng.uniform(-np.pi, np.pi, 3)
                                                                   for r in ("key", "query")}) for _ in range(circuits)]
            native = [compile_native(p, placement, chip, measure=False).ops for p in progs]
            clean = probabilities(native, placement, chip, noisy=False)
            noisy = probabilities(native, placement, chip)
            keep = chip_noise(template_native_ops((layout, "QK", basis), placement, chip), placement, chip)[0]
            for cols in PAIR_COLUMNS[layout]:
                e, e2 = parity(clean, cols, k), parity(noisy, cols, k)
                s = float(e @ e2 / (e @ e)) if float(e @ e) > 1e-12 else float("nan")
                slopes.append(s)
                residuals.append(float(np.max(np.abs(e2 - s * e))))
        rows.append({"placement": list(placement), "folded_keep": keep, "shrink_min": float(np.nanmin(slopes)),
                     "shrink_mean": float(np.nanmean(slopes)), "shrink_max": float(np.nanmax(slopes)),
                     "max_residual": float(np.nanmax(residuals))})
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--chip", default="aspen-8")
    ap.add_argument("--layout", default="line6", choices=("line6", "4q"))
    ap.add_argument("--circuits", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--all", action="store_true", help="every placement of the layout, not only the packer's")
    ap.add_argument("--json", default="", help="also write the rows to this file")
    args = ap.parse_args(argv)
    if args.circuits < 2:
        print("noise_shrink.py: --circuits must be >= 2", file=sys.stderr)
        return 2
    print(describe(), flush=True)
    rows = shrink_rows(args.chip, args.layout, args.circuits, args.seed, args.all)
    print("| placement | folded keep | gate-by-gate shrink min / mean / max | largest residual |")
    print("| --- | --- | --- | --- |")
    for r in rows:
        print(f"| {'-'.join(map(str, r['placement']))} | {r['folded_keep']:.4f} | {r['shrink_min']:.4f} / "
              f"{r['shrink_mean']:.4f} / {r['shrink_max']:.4f} | {r['max_residual']:.2e} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"machine": describe(), "args": vars(args), "rows": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
