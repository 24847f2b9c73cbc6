"""Helpers the test modules share: small configurations, a genuine rollout batch, launching a run,
finding its processes, waiting with a bound, reading its metrics and recordings."""

from __future__ import annotations

import contextlib
import csv
import importlib
import importlib.util
import io
import itertools
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from functools import cache
from pathlib import Path

import numpy as np
import torch

from common.config import Config, load_config
from common.errors import run_main
from common.model.policy import AttentionModel
from common.rerun_log import metric_path
from common.vrp import generate
from common.wire.messages import RolloutBatch
from supervision.children import pids_matching

ROOT = Path(__file__).resolve().parent.parent  # the repository


def small_config(preset: str = "kool-cvrp20", **train: object) -> Config:
    """A preset shrunk for tests: tiny model, few small batches."""
    over = [
        "model.embed_dim=32", "model.ff_hidden=64", "model.encoder_layers=2",
        "train.batches_per_epoch=2", "train.batch_size=16", "train.val_size=32", "train.ttest_size=64",
    ]
    cfg = load_config(preset, overrides=over)
    if cfg.model.classical_heads:
        cfg.model.classical_heads = 4
    if cfg.model.quantum_heads:
        cfg.model.quantum_heads = 2
    cfg.model.decoder_heads = 4
    for k, v in train.items():
        setattr(cfg.train, k, v)
    return cfg.validate()


def rollout_batch(split: bool = True) -> RolloutBatch:
    cfg = small_config("paper" if split else "kool-cvrp20")
    policy = AttentionModel(cfg)
    inst = generate(cfg.problem, 8, 5)
    with torch.no_grad():
        roll = policy.decode(inst, "sample", torch.Generator().manual_seed(1))
        bl = policy.eval().decode(inst, "greedy")
    return RolloutBatch("a0", 77, 3, 12, 2, inst, roll.actions, roll.cost, roll.log_likelihood, bl.cost, 99,
                        bl.actions)


SMALL = ["--preset", "kool-cvrp20", "--batch-size", "64", "--set", "model.embed_dim=32", "--set", "model.ff_hidden=64",
         "--set", "model.encoder_layers=2", "--set", "model.classical_heads=4", "--set", "model.decoder_heads=4",
         "--set", "train.val_size=256", "--set", "train.ttest_size=256", "--set", "train.lr=3e-4"]
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


def launch_run(tmp: Path, run: str, *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "launch.local", "--runs-dir", str(tmp), "--run-id", run, *args],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=ENV)


def pids(*needles: str) -> list[int]:
    return pids_matching(*needles)


@contextlib.contextmanager
def held(*pids: int) -> Iterator[None]:
    """The processes `pids` stopped (SIGSTOP) for the block and continued after it: what drives a
    run held while a test's fault goes in, so that the run cannot end first on a fast machine."""
    for pid in pids:
        os.kill(pid, signal.SIGSTOP)
    try:
        yield
    finally:
        for pid in pids:
            os.kill(pid, signal.SIGCONT)


def wait_for(pred, timeout: float = 120.0) -> None:  # a bound against hangs, not a timing assertion
    end = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < end, "condition not reached"
        time.sleep(0.1)


def metrics(run_dir: Path) -> list[dict[str, str]]:
    with (run_dir / "metrics.csv").open() as f:
        return list(csv.DictReader(f))


def series(rec: dict, entity: str) -> dict[int, float]:
    cols = rec[entity]
    return {int(v): float(x[0]) for v, x in zip(cols["policy_version"], cols["Scalars:scalars"])}


def check_curves(run_dir: Path, rec: dict) -> None:
    with (run_dir / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    for name in ("cost", "baseline_cost", "val_cost", "loss", "lr"):
        got = series(rec, metric_path("/train", name))
        assert len(got) == len(rows)
        for r in rows:  # one value per epoch, at the epoch's last version
            assert abs(got[int(r["version"])] - float(r[name])) <= 1e-6 * max(1.0, abs(float(r[name])))


# Malformed VRPLIB files: {name: (text, what the error must say)}
BAD_INSTANCES = {
    "missing_depot": ("NAME : x\nTYPE : CVRP\nDIMENSION : 3\nEDGE_WEIGHT_TYPE : EUC_2D\nCAPACITY : 10\n"
                      "NODE_COORD_SECTION\n1 0 0\n2 1 1\n3 2 2\nDEMAND_SECTION\n1 0\n2 3\n3 4\nEOF\n", "DEPOT"),
    "negative": ("NAME : x\nTYPE : CVRP\nDIMENSION : 3\nEDGE_WEIGHT_TYPE : EUC_2D\nCAPACITY : 10\n"
                 "NODE_COORD_SECTION\n1 0 0\n2 1 1\n3 2 2\nDEMAND_SECTION\n1 0\n2 -3\n3 4\n"
                 "DEPOT_SECTION\n1\n-1\nEOF\n", "negative"),
    "nan": ("NAME : x\nTYPE : CVRP\nDIMENSION : 3\nEDGE_WEIGHT_TYPE : EUC_2D\nCAPACITY : 10\n"
            "NODE_COORD_SECTION\n1 0 0\n2 1 1\n3 2 2\nDEMAND_SECTION\n1 0\n2 nan\n3 4\n"
            "DEPOT_SECTION\n1\n-1\nEOF\n", "NaN"),
    "over_capacity": ("NAME : x\nTYPE : CVRP\nDIMENSION : 3\nEDGE_WEIGHT_TYPE : EUC_2D\nCAPACITY : 10\n"
                      "NODE_COORD_SECTION\n1 0 0\n2 1 1\n3 2 2\nDEMAND_SECTION\n1 0\n2 30\n3 4\n"
                      "DEPOT_SECTION\n1\n-1\nEOF\n", "exceeds capacity"),
    "dimension": ("NAME : x\nTYPE : CVRP\nDIMENSION : 4\nEDGE_WEIGHT_TYPE : EUC_2D\nCAPACITY : 10\n"
                  "NODE_COORD_SECTION\n1 0 0\n2 1 1\n3 2 2\nDEMAND_SECTION\n1 0\n2 3\n3 4\n"
                  "DEPOT_SECTION\n1\n-1\nEOF\n", "DIMENSION"),
    "garbage": ("\x00\x01 this is not vrplib at all {{{\n", "missing|cannot parse"),
}


def run_module(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    """`python *args` in `cwd` (default: the repository), output captured."""
    return subprocess.run([sys.executable, *args], cwd=cwd, capture_output=True, text=True, timeout=600)


def call_module(module: str, *args: str) -> subprocess.CompletedProcess:
    """`python -m module *args` run in this process: `run_main(main, argv)`, which is what the
    module's `__main__` runs, with the same exit code and printed output, and no Python and torch
    start-up to pay. Log records go to pytest's capture, not to the returned stderr: a test of
    logged warnings, of the working directory or of the process itself uses `run_module`."""
    entry = importlib.import_module(module if "." in module else f"{module}.__main__")
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = run_main(entry.main, list(args))
        except SystemExit as exc:  # argparse's own errors leave this way, as in the process
            code = exc.code if isinstance(exc.code, int) else 1
    return subprocess.CompletedProcess([module, *args], code, out.getvalue(), err.getvalue())


class Clock:
    """A monotonic clock a test moves by hand (`clock.t += 11`)."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


# ------------------------------------------------------------------ brute-force references (tiny instances)
def partitions(items: list[int]):
    if not items:
        yield []
        return
    first, rest = items[0], items[1:]
    for p in partitions(rest):
        for i in range(len(p)):
            yield p[:i] + [[first, *p[i]]] + p[i + 1:]
        yield [[first], *p]


def dist(c: np.ndarray, a: int, b: int) -> float:
    return math.hypot(*(c[a] - c[b]))


def cvrp_optimum(c: np.ndarray, demand: np.ndarray, cap: int) -> tuple[float, list[list[int]]]:
    """Set partitions into capacity-feasible trips, each trip's best order by permutations."""
    @cache
    def trip(cs: frozenset) -> tuple[float, tuple[int, ...]]:
        best = (math.inf, ())
        for perm in itertools.permutations(sorted(cs)):
            seq = (0, *perm, 0)
            cost = sum(dist(c, a, b) for a, b in zip(seq, seq[1:]))
            best = min(best, (cost, perm))
        return best

    best = (math.inf, [])
    for part in partitions(list(range(1, len(demand)))):
        if any(sum(demand[i] for i in r) > cap for r in part):
            continue
        trips = [trip(frozenset(r)) for r in part]
        total = sum(t[0] for t in trips)
        if total < best[0]:
            best = (total, [list(t[1]) for t in trips])
    return best


def sdvrp_optimum(c: np.ndarray, demand: np.ndarray, cap: int) -> float:
    """Shortest action sequence cost over the env's action space (deliver min(remaining, load))."""
    n = len(demand)

    @cache
    def go(cur: int, rem: tuple[int, ...], load: int) -> float:
        if sum(rem) == 0:
            return dist(c, cur, 0)
        best = math.inf
        if cur != 0:
            best = dist(c, cur, 0) + go(0, rem, cap)
        if load > 0:
            for a in range(1, n):
                if a != cur and rem[a] > 0:
                    d = min(rem[a], load)
                    r = list(rem)
                    r[a] -= d
                    best = min(best, dist(c, cur, a) + go(a, tuple(r), load - d))
        return best

    return go(0, tuple(int(x) for x in demand), cap)


def tiny(seed: int, n: int, cap: int, hi: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    c = rng.random((n + 1, 2))
    d = rng.integers(1, hi + 1, n + 1)
    d[0] = 0
    return c, d
