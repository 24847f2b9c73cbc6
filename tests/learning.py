"""The learning tests' one harness: a short run, its greedy validation cost before and after, and
the deliberately broken update every learning test is checked against.

A short training run is chaotic: a difference in the last bit of one kernel's result (AVX2 against
AVX-512 or AMX kernels, oneDNN's choices, 1 or 2 threads) grows within a few steps into a different
trajectory, as different as another seed's. So a learning test's bound is not set just above one
machine's result: it lies between the spread over seeds of the trained runs and that of the same
runs with a broken update (`python -m tests.learning_spread`, figures in docs/testing.md).

The bound is on the trained greedy validation cost itself, not on its ratio to the untrained cost:
the untrained cost varies with the seed far more (12 to 18 on the cases here) than the trained one
does (7.4 to 7.9), so a ratio's spread is mostly the starting point's.

The broken update shuffles the advantages within each batch: every route's log-likelihood is
weighted by another route's advantage. The gradient then has the real update's size and noise but
no expected direction, so a run with it must not learn; a test that such a run passes tests nothing.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from tests.helpers import ENV, SMALL, metrics

UPDATES = ("reinforce", "shuffled", "reversed")
"""The real update and two broken ones: the advantages permuted within each batch (no expected
direction: what sets the bounds), or negated (the gradient climbs the cost: the suite's control)."""
CONTROL = "reversed"
"""The broken update each in-process learning test also runs, which must stay above its bound. Not
`shuffled`: its runs drift at random, and though none of the 21 measured reached a bound, the
lowest came within 1.5 of one; a control that may pass on some CPU is the flake this harness removes."""


@dataclass(frozen=True)
class LearningCase:
    """One learning test's run: a preset shrunk by `overrides`; `bound`: the greedy validation cost
    the trained run must end below and the run with the broken update must stay above."""

    preset: str
    overrides: tuple[str, ...]
    bound: float
    distributed: bool = False
    """True: `overrides` are `launch.local` arguments, the run is a learner and 2 actor processes."""


CASES: dict[str, LearningCase] = {
    # tests/common/quantum/test_quantum.py: the paper's model (d 64, 2 layers x 4 quantum heads, FF dropout)
    # on SDVRP with Kool's demands (1..9 of 30). On the paper's own demands (k/10 of 1, k up to 23) most
    # of the cost is the depot trips that the demands force: 2 epochs take 4-14 % off, within reach of
    # the broken update's drift (docs/testing.md), so they cannot tell learning from noise this quickly.
    "quantum": LearningCase("paper", (
        "problem.num_customers=20", "problem.demand_high=9", "problem.capacity=30",
        "model.embed_dim=64", "model.ff_hidden=128", "model.encoder_layers=2", "model.quantum_heads=4",
        "model.decoder_heads=4", "train.batches_per_epoch=40", "train.batch_size=128", "train.lr=1e-3",
        "train.val_size=256", "train.epochs=2", "train.lr_schedule=constant", "train.baseline=ttest",
        "train.ttest_size=512"), bound=11.0),
    # tests/learner/test_trainer.py: kool-cvrp20, d 64, 2 layers of 8 classical heads
    "classical": LearningCase("kool-cvrp20", (
        "model.embed_dim=64", "model.ff_hidden=128", "model.encoder_layers=2", "train.batches_per_epoch=40",
        "train.batch_size=128", "train.lr=1e-3", "train.val_size=256", "train.ttest_size=512",
        "train.epochs=2"), bound=9.5),
    # tests/system/test_distributed.py: the learner and 2 actors over Zenoh, 4 epochs x 15 x 64 (which
    # version each batch was sampled under depends on timing, so these runs are not reproducible)
    "distributed": LearningCase(SMALL[1], ("--actors", "2", "--epochs", "4", "--batches", "15", *SMALL[2:]),
                                bound=11.0, distributed=True),
}
BROKEN = Path(__file__).resolve().parent / "broken"
"""A folder whose sitecustomize breaks the update in every process started with it on PYTHONPATH."""


@contextlib.contextmanager
def broken_update(update: str, seed: int = 0) -> Iterator[None]:
    """`reinforce`: nothing changed. `shuffled`: the learner's REINFORCE loss sees each batch's
    advantages in a random order (a fixed generator, so the control is as reproducible as the run).
    `reversed`: it sees them negated."""
    if update not in UPDATES:
        raise ValueError(f"update {update!r} (known: {', '.join(UPDATES)})")
    if update == "reinforce":
        yield
        return
    import learner.core as core
    from learner.reinforce import reinforce_loss

    gen = torch.Generator().manual_seed(seed)

    def shuffled(cost: Tensor, baseline_cost: Tensor, ll: Tensor, weight: Tensor | None = None) -> Tensor:
        perm = torch.randperm(cost.numel(), generator=gen).to(cost.device)
        return reinforce_loss(cost[perm], baseline_cost[perm], ll, weight)

    def reversed_(cost: Tensor, baseline_cost: Tensor, ll: Tensor, weight: Tensor | None = None) -> Tensor:
        return reinforce_loss(baseline_cost, cost, ll, weight)

    real = core.reinforce_loss
    core.reinforce_loss = shuffled if update == "shuffled" else reversed_
    try:
        yield
    finally:
        core.reinforce_loss = real


@dataclass
class Learned:
    before: float
    rows: list[dict[str, Any]]
    out: str = ""

    @property
    def after(self) -> float:
        return float(self.rows[-1]["val_cost"])

    @property
    def ratio(self) -> float:
        return self.after / self.before


def check(got: Learned, name: str, update: str) -> None:
    """The learning test's verdict: trained below case `name`'s bound (and below its own start),
    broken above it."""
    bound = CASES[name].bound
    if update == "reinforce":
        assert got.after < bound and got.after < got.before, (got.before, got.rows)
    else:
        assert got.after > bound, (got.before, got.rows)


def learn(name: str, run_dir: Path, update: str = "reinforce", seed: int | None = None) -> Learned:
    """Case `name`'s run under `update`, with train.seed `seed` (default: the preset's, as the tests
    run it); the same seed seeds the broken update's shuffles. A distributed case returns the
    launcher's output in `out`."""
    from common.config import config_from_dict, load_config
    from learner.trainer import Trainer

    case = CASES[name]
    if case.distributed:
        p = launch(run_dir, name, update, *case.overrides, *(["--seed", str(seed)] if seed is not None else []))
        out, _ = p.communicate(timeout=600)
        assert p.returncode == 0, out
        rows: list[dict[str, Any]] = list(metrics(run_dir))
        fresh = Trainer(config_from_dict(tomllib.loads((run_dir / "config.toml").read_text())),
                        run_dir.parent / f"{run_dir.name}-untrained", progress=False)
        # the same seed: the learner's initial weights and validation set
        return Learned(fresh.core.validate(fresh.val_set), rows, out)
    over = [*case.overrides, *([f"train.seed={seed}"] if seed is not None else [])]
    cfg = load_config(case.preset, overrides=over)
    torch.manual_seed(cfg.train.seed)
    with broken_update(update, cfg.train.seed):
        t = Trainer(cfg, run_dir, progress=False)
        before = t.core.validate(t.val_set)
        rows = t.run()
    return Learned(before, rows)


def launch(run_dir: Path, name: str, update: str, *args: str) -> subprocess.Popen[str]:
    """`python -m launch.local` into `run_dir` with the preset of case `name`; under the broken update
    every process it starts has it too (BROKEN on PYTHONPATH)."""
    env = {**ENV}
    if update != "reinforce":
        env["QROUTE_BROKEN_UPDATE"] = update
        env["PYTHONPATH"] = os.pathsep.join([str(BROKEN), *filter(None, [env.get("PYTHONPATH")])])
    return subprocess.Popen([sys.executable, "-m", "launch.local", "--runs-dir", str(run_dir.parent),
                             "--run-id", run_dir.name, "--preset", CASES[name].preset, *args],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
