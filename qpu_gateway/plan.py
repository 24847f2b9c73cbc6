"""Print a packing plan: which placements of a layout a chip's calls would use, and their scores.

    python -m qpu_gateway.plan --chip CHIP --layout L [--count K] [--objective count|fidelity|threshold]
        [--threshold F] [--json]

`--json` prints `{"placements": [[qubit, ...] in path order, ...], "scores": [...], "score":
product, ...}`; placements are sorted by score, best first (qpu_gateway/packing.py, objectives;
qpu_gateway/fidelity.py, the score).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence

from common.errors import ConfigError, run_main
from common.wire.protocol import LAYOUTS
from qpu_gateway.packing import OBJECTIVES, pack_scored
from qpu_gateway.topology import load_chip


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m qpu_gateway.plan", description=__doc__.split("\n\n")[0])
    ap.add_argument("--chip", default="aspen-8", help="aspen-8, square:RxC, line:N, or an ISA/JSON/edge-list file")
    ap.add_argument("--layout", required=True, choices=LAYOUTS)
    ap.add_argument("--count", type=int, default=None, help="exactly this many placements (the best K)")
    ap.add_argument("--objective", default="fidelity", choices=OBJECTIVES)
    ap.add_argument("--threshold", type=float, default=None, help="with --objective threshold: the least score")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.objective == "threshold" and args.threshold is None:
        raise ConfigError("--objective threshold needs --threshold F")
    if args.threshold is not None and not 0.0 <= args.threshold <= 1.0:
        raise ConfigError(f"--threshold must be in [0, 1], got {args.threshold}")
    chip = load_chip(args.chip)
    pk = pack_scored(chip, args.layout, args.objective, args.threshold or 0.0, args.count)
    if args.json:
        print(json.dumps({"chip": chip.name, "layout": args.layout, "objective": pk.objective,
                          "placements": [list(p) for p in pk.placements], "scores": pk.scores, "score": pk.score,
                          "optimal": pk.optimal, "calibrated": chip.calibrated}))
    else:
        print(pk.describe())
        for p, s in zip(pk.placements, pk.scores):
            print(f"  {' - '.join(str(q) for q in p)}: {s:.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
