"""Serial training: the learner with an in-process actor, no network.

One REINFORCE step: encode the batch once (with gradients); sample routes from the detached
embeddings (no graph through the decoder loop); greedy-roll the baseline policy; then evaluate
the sampled routes' log-likelihood with teacher forcing, all decoder steps at once, and step
Adam. The sampled and teacher-forced log-likelihoods are the same quantity (tested).
"""

from __future__ import annotations

import csv
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from common.config import Config, config_from_dict
from common.model.policy import AttentionModel
from common.vrp import generate, stream_seed
from common.vrp.env import Instances
from learner.baselines import Baseline, ExponentialBaseline, RolloutBaseline, WarmupBaseline
from learner.checkpoint import latest_checkpoint, load_checkpoint, save_checkpoint
from learner.reinforce import learning_rate, reinforce_loss

log = logging.getLogger(__name__)

METRICS = ["epoch", "version", "cost", "baseline_cost", "win_rate", "loss", "lr", "grad_norm",
           "baseline_updates", "val_cost", "instances_per_s", "epoch_s"]

# Seed-stream tags (the data of epoch e, batch b is stream_seed(seed, TAG, e, b)).
DATA, VAL, HELD, INIT, CALIB = 0, 1, 2, 3, 4


def build_baseline(cfg: Config, policy: AttentionModel) -> Baseline:
    t = cfg.train
    if t.baseline == "exponential":
        return ExponentialBaseline(t.exp_beta)

    def held(k: int) -> Instances:
        return generate(cfg.problem, t.ttest_size, stream_seed(t.seed, HELD, k))

    inner = RolloutBaseline(policy, t.baseline, held, alpha=t.ttest_alpha)
    if t.warmup_epochs > 0:
        return WarmupBaseline(inner, t.warmup_epochs, t.exp_beta)
    return inner


@dataclass
class StepStats:
    cost: float
    baseline_cost: float
    loss: float
    grad_norm: float


def reinforce_step(policy: AttentionModel, optimizer: torch.optim.Optimizer, inst: Instances,
                   baseline: Callable[[Instances, torch.Tensor], torch.Tensor], sampler: torch.Generator,
                   grad_clip: float) -> StepStats:
    """One REINFORCE update; `baseline(inst, sampled_cost)` gives the baseline costs."""
    policy.train()
    h = policy.encode(inst)
    with torch.no_grad():
        roll = policy.decode(inst, "sample", sampler, h=h.detach())
    bl = baseline(inst, roll.cost)
    ll = policy.evaluate(inst, roll.actions, h=h)
    loss = reinforce_loss(roll.cost, bl, ll)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    gn = torch.nn.utils.clip_grad_norm_(policy.parameters(), grad_clip)
    optimizer.step()
    return StepStats(float(roll.cost.mean()), float(bl.mean()), loss.item(), float(gn))


@dataclass
class Trainer:
    cfg: Config
    run_dir: Path
    progress: bool = True
    policy: AttentionModel = field(init=False)
    optimizer: torch.optim.Optimizer = field(init=False)
    baseline: Baseline = field(init=False)
    sampler: torch.Generator = field(init=False)
    epoch: int = 0
    version: int = 0

    def __post_init__(self) -> None:
        torch.manual_seed(stream_seed(self.cfg.train.seed, INIT))
        self.policy = AttentionModel(self.cfg)
        self.optimizer = torch.optim.Adam(self.policy.parameters(), lr=self.cfg.train.lr)
        self.sampler = torch.Generator().manual_seed(stream_seed(self.cfg.train.seed, DATA, -1))
        self.val_set = generate(self.cfg.problem, self.cfg.train.val_size, stream_seed(self.cfg.train.seed, VAL))
        self.calib_set = generate(self.cfg.problem, max(self.cfg.train.batch_size, 512),
                                  stream_seed(self.cfg.train.seed, CALIB))
        self.policy.calibrate_norms(self.calib_set)
        self.baseline = build_baseline(self.cfg, self.policy)
        self.run_dir = Path(self.run_dir)

    # ------------------------------------------------------------------ one step
    def step(self, inst: Instances) -> StepStats:
        s = reinforce_step(self.policy, self.optimizer, inst, self.baseline.eval, self.sampler,
                           self.cfg.train.grad_clip)
        self.version += 1
        return s

    def batch(self, epoch: int, b: int) -> Instances:
        return generate(self.cfg.problem, self.cfg.train.batch_size, stream_seed(self.cfg.train.seed, DATA, epoch, b))

    @torch.no_grad()
    def validate(self) -> float:
        self.policy.eval()
        costs = [self.policy.decode(self.val_set.index(slice(i, i + 1024)), "greedy").cost
                 for i in range(0, self.val_set.batch_size, 1024)]
        self.policy.train()
        return float(torch.cat(costs).mean())

    # ------------------------------------------------------------------ epochs
    def train_epoch(self) -> dict[str, Any]:
        t = self.cfg.train
        e = self.epoch
        lr = learning_rate(t, e)
        for g in self.optimizer.param_groups:
            g["lr"] = lr
        t0 = time.perf_counter()
        stats: list[StepStats] = []
        bar = tqdm(range(t.batches_per_epoch), desc=f"epoch {e}", disable=not self.progress, leave=False)
        for b in bar:
            s = self.step(self.batch(e, b))
            stats.append(s)
            bar.set_postfix(cost=f"{s.cost:.3f}", bl=f"{s.baseline_cost:.3f}")
        train_s = time.perf_counter() - t0
        win = self.baseline.win_share()
        self.policy.calibrate_norms(self.calib_set)
        self.baseline.epoch_end(self.policy, e)
        val = self.validate()
        n = len(stats)
        row = {
            "epoch": e,
            "version": self.version,
            "cost": sum(s.cost for s in stats) / n,
            "baseline_cost": sum(s.baseline_cost for s in stats) / n,
            "win_rate": win,
            "loss": sum(s.loss for s in stats) / n,
            "lr": lr,
            "grad_norm": sum(s.grad_norm for s in stats) / n,
            "baseline_updates": self.baseline.updates,
            "val_cost": val,
            "instances_per_s": n * t.batch_size / train_s,
            "epoch_s": time.perf_counter() - t0,
        }
        self.epoch += 1
        return row

    def run(self, epochs: int | None = None) -> list[dict[str, Any]]:
        """Train until `epochs` epochs are done in total (default: the config's), checkpointing each."""
        total = self.cfg.train.epochs if epochs is None else epochs
        self.run_dir.mkdir(parents=True, exist_ok=True)
        (self.run_dir / "config.toml").write_text(self.cfg.to_toml())
        rows = []
        while self.epoch < total:
            row = self.train_epoch()
            self._append_metrics(row)
            self.save()
            log.info("epoch %d: cost %.4f baseline %.4f val %.4f (%.0f inst/s)", row["epoch"], row["cost"],
                     row["baseline_cost"], row["val_cost"], row["instances_per_s"])
            rows.append(row)
        return rows

    def _append_metrics(self, row: dict[str, Any]) -> None:
        path = self.run_dir / "metrics.csv"
        new = not path.exists()
        with path.open("a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=METRICS)
            if new:
                w.writeheader()
            w.writerow(row)

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        return {
            "model": self.policy.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "baseline": self.baseline.state_dict(),
            "rng": {"sampler": self.sampler.get_state(), "torch": torch.get_rng_state()},
            "epoch": self.epoch,
            "version": self.version,
            "config": self.cfg.to_dict(),
        }

    def save(self) -> Path:
        return save_checkpoint(self.run_dir / "checkpoints", self.version, self.state_dict())

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.policy.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.baseline.load_state_dict(state["baseline"])
        self.sampler.set_state(state["rng"]["sampler"])
        torch.set_rng_state(state["rng"]["torch"])
        self.epoch = int(state["epoch"])
        self.version = int(state["version"])
        self._truncate_metrics(self.epoch)

    def _truncate_metrics(self, epoch: int) -> None:
        """Drop metric rows of epochs after the checkpoint (a crash between csv and checkpoint)."""
        path = self.run_dir / "metrics.csv"
        if not path.exists():
            return
        with path.open() as f:
            rows = [r for r in csv.DictReader(f) if int(r["epoch"]) < epoch]
        with path.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=METRICS)
            w.writeheader()
            w.writerows(rows)

    @classmethod
    def resume(cls, run_dir: str | Path, progress: bool = True, overrides: dict[str, Any] | None = None
               ) -> Trainer:
        """Continue a run from its newest checkpoint (same config, RNG, optimizer and baseline)."""
        run_dir = Path(run_dir)
        ckpt = latest_checkpoint(run_dir / "checkpoints")
        state = load_checkpoint(ckpt if ckpt is not None else run_dir)
        data = state["config"]
        if overrides:
            data = {**data, "train": {**data["train"], **overrides}}
        trainer = cls(config_from_dict(data), run_dir, progress)
        trainer.load_state_dict(state)
        return trainer


def policy_from_checkpoint(path: str | Path) -> tuple[AttentionModel, Config, dict[str, Any]]:
    state = load_checkpoint(path)
    cfg = config_from_dict(state["config"])
    policy = AttentionModel(cfg)
    policy.load_state_dict(state["model"])
    policy.eval()
    return policy, cfg, state
