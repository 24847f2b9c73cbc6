"""The spread of the learning tests' ratios over seeds and kernel settings, real and broken update.

    python -m tests.learning_spread [--cases quantum classical] [--seeds 0 1 2] [--settings ...]

Each run is a fresh process (PyTorch and oneDNN read their dispatch variables at start-up), with
the setting's threads; the rows print as they come, then a table per case: the trained and the
broken runs' final greedy validation costs, to be held apart by the case's bound (tests/learning.py).
A 1-thread setting runs two processes side by side (the ratios do not depend on timing).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

# name: (environment, threads). ATEN_CPU_CAPABILITY picks PyTorch's vectorised kernels (default:
# none), ONEDNN_MAX_CPU_ISA caps oneDNN's; on a CPU without AVX-512 some of these coincide.
SETTINGS: dict[str, tuple[dict[str, str], int]] = {
    "native-2t": ({}, 2),
    "native-1t": ({}, 1),
    "aten-default-2t": ({"ATEN_CPU_CAPABILITY": "default"}, 2),
    "aten-avx2-2t": ({"ATEN_CPU_CAPABILITY": "avx2"}, 2),
    "onednn-avx2-2t": ({"ONEDNN_MAX_CPU_ISA": "AVX2"}, 2),
}
ROOT = Path(__file__).resolve().parent.parent


def one(case: str, seed: int, update: str, threads: int) -> dict:
    import torch

    from common.machine import machine_info
    from tests.learning import learn

    torch.set_num_threads(threads)
    with tempfile.TemporaryDirectory() as d:
        got = learn(case, Path(d) / "run", update=update, seed=seed)
    return {"case": case, "seed": seed, "update": update, "before": got.before,
            "after": float(got.rows[-1]["val_cost"]), "ratio": got.ratio,
            "isa": torch.backends.cpu.get_cpu_capability(), "threads": torch.get_num_threads(),
            "cpu": machine_info()["cpu"], "flags": machine_info()["flags"]}


def spawn(case: str, seed: int, update: str, setting: str) -> dict:
    env_extra, threads = SETTINGS[setting]
    env = {**os.environ, **env_extra}
    out = subprocess.run([sys.executable, "-m", "tests.learning_spread", "--one", case, str(seed), update,
                          str(threads)], cwd=ROOT, env=env, capture_output=True, text=True, check=True)
    row = json.loads(out.stdout.strip().splitlines()[-1])
    row["setting"] = setting
    print(json.dumps(row), flush=True)
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", nargs="+", default=["quantum", "classical"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--updates", nargs="+", default=["reinforce", "shuffled"])
    ap.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    ap.add_argument("--from-log", nargs="+", type=Path, metavar="LOG",
                    help="print the tables from the rows of earlier runs' output instead of running")
    ap.add_argument("--one", nargs=4, metavar=("CASE", "SEED", "UPDATE", "THREADS"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one:
        print(json.dumps(one(args.one[0], int(args.one[1]), args.one[2], int(args.one[3]))))
        return 0
    from common.machine import describe
    from tests.learning import CASES

    rows: list[dict] = []
    if args.from_log:
        for log in args.from_log:
            rows += [json.loads(line) for line in log.read_text().splitlines() if line.startswith("{")]
        args.cases = [c for c in args.cases if any(r["case"] == c for r in rows)]
        args.settings = []
    else:
        print("# machine:", describe(), flush=True)
    for setting in args.settings:
        jobs = 2 // SETTINGS[setting][1]
        todo = [(c, s, u, setting) for c in args.cases for u in args.updates for s in args.seeds]
        with ThreadPoolExecutor(jobs) as pool:
            rows += list(pool.map(lambda t: spawn(*t), todo))
    for c in args.cases:
        print(f"\n{c} (bound {CASES[c].bound}): greedy validation cost after training (before; after / before)")
        for u in args.updates:
            got = [r for r in rows if r["case"] == c and r["update"] == u]
            after = [r["after"] for r in got]
            print(f"  {u:9s} n={len(got):2d} after min {min(after):.3f} max {max(after):.3f}")
            for r in got:
                print(f"    {r['setting']:16s} seed {r['seed']:5d}: {r['after']:.3f} "
                      f"({r['before']:.3f}; {r['ratio']:.3f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
