"""The policy-lag replay: a soak's learner resumed in one process from its checkpoint before it
collapsed, its batches sampled by the weights of `--lag` versions ago (as two actors sample on
average), with the off-policy estimator of today against the one before it.

    python -m benchmarks.lag_replay [--epochs 40] [--seeds 0 1 2 3] [--variants ...] [--jobs 2]

The checkpoint (benchmarks/data/soak1235_epoch222/, provenance there) is the chaos soak's learner
of 2026-12-24 at epoch 222 of 310 (`python -m benchmarks.chaos --minutes 60 --every 60 --seed 3
--epochs 310 --batches 80 --no-baseline --tail-minutes 90 --train-seed 1235`): the `paper` model
of the soak (d 16, 1 layer, 2 quantum heads on the exact simulator), 10 baseline updates so far,
validation 21.13. That soak's validation cost rose from 21.2 at epoch 235 to 25.4 at its end, with
its gradient norms from ~70 to thousands and its baseline win share from 0.46 to 0.01.

Variants (each a fresh process resumed from the same checkpoint; `--seeds` seed the sampler, the
instances are the run's own):
- `on-policy`: every batch sampled by the current weights (the serial trainer's own loop);
- `lag`: sampled by the weights of `--lag` versions ago, weighted by the truncated importance
  ratio against those weights (`PublishedPolicies`, the distributed learner's own recompute), with
  the estimator of learner/reinforce.py (advantages centred leave-one-out when weighted);
- `lag-uncentred`: the same, with the estimator before that centring (mean of w * (L - L_BL) *
  log p): the distributed learner until 2026-12-24.

Prints the machine, then one JSON line per run (validation cost every 5 epochs, the final one, the
largest gradient norm, the smallest epoch's baseline win share, whether it collapsed: a final
validation cost above the checkpoint's by more than 1.0), then a summary per variant.
"""

from __future__ import annotations

import argparse
import copy
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from common.machine import describe
from common.threads import set_threads

CHECKPOINT = Path(__file__).resolve().parent / "data" / "soak1235_epoch222"
VARIANTS = ("on-policy", "lag", "lag-uncentred")
COLLAPSE = 1.0  # a run "collapsed" when its final validation cost is this much above the checkpoint's


def uncentred_loss(cost: Tensor, baseline_cost: Tensor, log_likelihood: Tensor, weight: Tensor | None = None) -> Tensor:
    """The REINFORCE estimator before 2026-12-24: mean(w * (L - L_BL) * log p), no centring."""
    adv = (cost - baseline_cost).detach()
    term = adv * log_likelihood
    if weight is not None:
        term = term * weight.detach()
    return term.mean()


def one(variant: str, seed: int, epochs: int, lag: int) -> dict[str, Any]:
    import learner.core as core_module
    from common.vrp.generate import training_starts
    from common.wire.messages import RolloutBatch
    from learner.core import AdmittedBatch, LearnerCore
    from learner.distributed import PublishedPolicies
    from learner.sources import InProcessActor
    from learner.trainer import Trainer

    class LaggedActor(InProcessActor):
        """The in-process actor, sampling with the weights of `lag` versions ago."""

        def __init__(self, *args: Any, **kw: Any) -> None:
            super().__init__(*args, fused=False, **kw)
            self.published: PublishedPolicies | None = None
            self.sampler_model: Any = None
            self.history: list[dict[str, Tensor]] = []

        def sample(self, core: LearnerCore, inst: Any, data_seed: int, started: float) -> AdmittedBatch:
            if self.published is None:
                self.published = PublishedPolicies(lag)
                self.sampler_model = copy.deepcopy(core.policy)
            self.published.record(core.version, core.policy)
            self.history = [*self.history, {k: v.detach().clone() for k, v in core.policy.state_dict().items()}]
            self.history = self.history[-(lag + 1):]
            version = core.version - (len(self.history) - 1)
            model = self.sampler_model
            model.load_state_dict(self.history[0])
            model.train()  # as actors sample
            with torch.no_grad():
                roll = model.decode(inst, "sample", self.sampler, first=training_starts(core.cfg, data_seed, inst),
                                    count_first=False)
            batch = RolloutBatch(actor="replay", incarnation=0, seq=0, policy_version=version, baseline_version=None,
                                 inst=inst, actions=roll.actions, cost=roll.cost, log_likelihood=roll.log_likelihood,
                                 baseline_cost=None, data_seed=data_seed)
            admitted = self.intake.check(batch)
            behaviour = None
            if version != core.version:
                behaviour = self.published.log_likelihood(version, inst, admitted.batch.actions, admitted.traj)
            return AdmittedBatch(admitted, started, behaviour_ll=behaviour)

    if variant == "lag-uncentred":
        core_module.reinforce_loss = uncentred_loss  # type: ignore[assignment]
    set_threads(1)
    with tempfile.TemporaryDirectory(prefix="lag-replay-") as d:
        run = Path(d) / "run"
        shutil.copytree(CHECKPOINT, run)
        trainer = Trainer.resume(run, progress=False)
        start, start_val = trainer.core.epoch, float(trainer.log.rows[-1]["val_cost"])
        source = InProcessActor(trainer.cfg) if variant == "on-policy" else LaggedActor(trainer.cfg)
        source.sampler.manual_seed(seed)
        t0 = time.perf_counter()
        rows = trainer.run(epochs=start + epochs, source=source)
        wall = time.perf_counter() - t0
    vals = [float(r["val_cost"]) for r in rows]
    return {"variant": variant, "seed": seed, "lag": 0 if variant == "on-policy" else lag, "from_epoch": start,
            "epochs": len(rows), "start_val": round(start_val, 3),
            "val_every_5": [round(v, 3) for v in vals[4::5]], "final_val": round(vals[-1], 3),
            "grad_norm_max": round(max(float(r["grad_norm_max"]) for r in rows), 1),
            "min_win_share": round(min(float(r["win_rate"]) for r in rows), 3),
            "mean_importance": round(sum(float(r["importance"]) for r in rows) / len(rows), 3),
            "collapsed": vals[-1] > start_val + COLLAPSE, "wall_s": round(wall)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--epochs", type=int, default=40)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    ap.add_argument("--lag", type=int, default=1)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--one", nargs=2, metavar=("VARIANT", "SEED"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.epochs < 1 or args.lag < 1 or args.jobs < 1 or (args.one and args.one[0] not in VARIANTS):
        print("lag_replay.py: --epochs, --lag and --jobs must be >= 1", file=sys.stderr)
        return 2
    if args.one:
        print("RUN " + json.dumps(one(args.one[0], int(args.one[1]), args.epochs, args.lag)), flush=True)
        return 0
    print(describe().replace("(2 threads)", "(1 thread per run)"), f"-- {args.jobs} runs at a time", flush=True)
    todo = [(v, s) for s in args.seeds for v in args.variants]
    running: list[subprocess.Popen[str]] = []
    results: list[dict[str, Any]] = []

    def reap(p: subprocess.Popen[str]) -> None:
        out, _ = p.communicate()
        for line in out.splitlines():
            if line.startswith("RUN "):
                results.append(json.loads(line[4:]))
                print(line[4:], flush=True)
        if p.returncode:
            last = out.strip().splitlines()[-1:]
            print(f"lag_replay.py: a run failed (exit {p.returncode}): {last}", file=sys.stderr)

    for v, s in todo:
        while len(running) >= args.jobs:
            running[0].wait()
            reap(running.pop(0))
        running.append(subprocess.Popen([sys.executable, "-m", "benchmarks.lag_replay", "--one", v, str(s),
                                         "--epochs", str(args.epochs), "--lag", str(args.lag)],
                                        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
    for p in running:
        reap(p)
    for v in args.variants:
        rs = [r for r in results if r["variant"] == v]
        if rs:
            print(f"{v}: {sum(r['collapsed'] for r in rs)} of {len(rs)} collapsed; final validation "
                  f"{min(r['final_val'] for r in rs):.3f}-{max(r['final_val'] for r in rs):.3f}; largest gradient "
                  f"norm {max(r['grad_norm_max'] for r in rs):.0f}", flush=True)
    return 0 if len(results) == len(todo) else 1


if __name__ == "__main__":
    raise SystemExit(main())
