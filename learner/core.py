"""The learner core: the policy, its optimizer and baseline, and the REINFORCE update.

It knows nothing of where rollouts come from (learner/sources.py: the in-process actor of a
serial run, learner/distributed.py: the actors' batches over Zenoh), of files or of logging
(learner/epoch_log.py); learner/trainer.py runs the one loop that joins them (docs/design.md,
Learner).

Numeric guard: an update whose loss or gradient norm is not finite is skipped and counted
(`numeric`, by reason): no Adam step, the version stays.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from common.config import Config
from common.device import resolve_device, resolve_precision
from common.model.policy import AttentionModel, greedy_costs
from common.vrp import stream_seed
from common.vrp.env import Instances, Trajectory, as_sets
from common.vrp.generate import generate_sets
from common.wire.protocol import Stream
from learner.baselines import Baseline, ExponentialBaseline, GroupBaseline, RolloutBaseline, WarmupBaseline
from learner.intake import Admitted, BaselineRef, finite_module, finite_tree
from learner.reinforce import importance_weights, learning_rate, reinforce_loss

log = logging.getLogger(__name__)


def calibration_set(cfg: Config, device: str | torch.device = "cpu") -> list[Instances]:
    """The fixed set the norms are calibrated on (`calibrate_norms`) at each epoch end."""
    return generate_sets(cfg.problem, max(cfg.train.batch_size, 512), stream_seed(cfg.train.seed, Stream.CALIB),
                         device)


def validation_set(cfg: Config, num: int | None = None, seed: int | None = None) -> list[Instances]:
    """A run's validation set (`train.val_size` instances from `train.seed`, unless given)."""
    return generate_sets(cfg.problem, num or cfg.train.val_size,
                         stream_seed(cfg.train.seed if seed is None else seed, Stream.VAL))


def build_baseline(cfg: Config, policy: AttentionModel, device: torch.device | None = None) -> Baseline:
    t = cfg.train
    if t.baseline == "exponential":
        return ExponentialBaseline(t.exp_beta)
    if t.baseline in ("group", "multistart"):  # no rollout, so no warm-up either
        return GroupBaseline(cfg.group)

    def held(k: int) -> list[Instances]:  # across sizes for a run across sizes (generate_sets)
        return generate_sets(cfg.problem, t.ttest_size, stream_seed(t.seed, Stream.HELD, k), device or "cpu")

    inner = RolloutBaseline(policy, t.baseline, held, alpha=t.ttest_alpha, decode=t.baseline_decode)
    if t.warmup_epochs > 0:
        return WarmupBaseline(inner, t.warmup_epochs, t.exp_beta)
    return inner


@dataclass
class StepStats:
    cost: float
    baseline_cost: float
    loss: float
    grad_norm: float
    importance: float = 1.0
    lag: int = 0
    advantage_std: float = 0.0
    skipped: str = ""  # why the step was not taken ("nonfinite_loss", "nonfinite_grad"), or ""


@dataclass
class AdmittedBatch:
    """One admitted batch, as a rollout source hands it to the core.

    `h`: the encoder output with its autograd graph when the source encoded the batch with the
    current weights (the in-process actor's fused encode), else None (the update encodes);
    `behaviour_ll`: the routes' log-likelihood [B] under the weights that sampled them, when those
    are not the current ones (the update weights the batch by the truncated importance ratio); None:
    sampled by the current weights. The source computes it (the distributed source recomputes it
    under the published weights of the batch's version, `PublishedPolicies`; never an actor's claim);
    `started`: perf_counter when the batch's production (serial) or arrival (distributed) began."""

    admitted: Admitted
    started: float
    h: Tensor | None = None
    behaviour_ll: Tensor | None = None

    @property
    def episodes(self) -> int:
        return self.admitted.batch.batch_size


def update(policy: AttentionModel, optimizer: torch.optim.Optimizer, inst: Instances, actions: Tensor,
           cost: Tensor, baseline_cost: Tensor, grad_clip: float, h: Tensor | None = None,
           behaviour_ll: Tensor | None = None, traj: Trajectory | None = None,
           skip_first: bool = False) -> StepStats:
    """The update: the routes' log-likelihood under the current weights (teacher forcing, all steps
    at once), REINFORCE against the baseline costs, truncated importance weights when the routes
    came from an older policy version (`behaviour_ll`), gradient clipping, one Adam step. A
    non-finite loss or gradient norm skips the step (no Adam update; `skipped` says why). `skip_first`:
    the routes' first step was forced (multi-start), not counted."""
    policy.train()
    ll = policy.evaluate(inst, actions, h=h, traj=traj, skip_first=skip_first)
    weight = None if behaviour_ll is None else importance_weights(ll, behaviour_ll)
    loss = reinforce_loss(cost, baseline_cost, ll, weight)
    optimizer.zero_grad(set_to_none=True)
    stats = StepStats(float(cost.mean()), float(baseline_cost.mean()), loss.item(), 0.0,
                      1.0 if weight is None else float(weight.mean()),
                      advantage_std=float((cost - baseline_cost).std()) if cost.numel() > 1 else 0.0)
    if not bool(torch.isfinite(loss)):
        stats.skipped = "nonfinite_loss"
        return stats
    loss.backward()
    gn = torch.nn.utils.clip_grad_norm_(policy.parameters(), grad_clip)
    stats.grad_norm = float(gn)
    if not bool(torch.isfinite(gn)):
        optimizer.zero_grad(set_to_none=True)
        stats.skipped = "nonfinite_grad"
        return stats
    optimizer.step()
    return stats


class LearnerCore:
    """Policy, optimizer, baseline and the counters of the updates (version, epoch, skips)."""

    def __init__(self, cfg: Config, init: dict[str, Any] | None = None) -> None:
        """`init`: a policy state dict the weights start from (`train.init`'s, read by the trainer)."""
        self.cfg = cfg
        self.device = resolve_device(cfg.train.device)
        cfg.train.precision = resolve_precision(cfg.train.precision, self.device)  # `auto` decided once, recorded
        torch.manual_seed(stream_seed(cfg.train.seed, Stream.INIT))
        self.policy = AttentionModel(cfg)  # initialised on the CPU: the same weights anywhere
        if init is not None:
            self.policy.load_state_dict(init)
        self.policy.to(self.device)
        self.optimizer = torch.optim.Adam(self.policy.parameters(), lr=cfg.train.lr)
        self.calib_set = calibration_set(cfg, self.device)
        self.policy.calibrate_norms(self.calib_set)
        self.baseline = build_baseline(cfg, self.policy, self.device)
        self.version = 0  # updates taken
        self.epoch = 0  # epochs finished
        self.epoch_steps = 0  # updates taken in the current epoch
        self.epoch_skips = 0  # updates skipped by the numeric guard in the current epoch
        self.recomputed_baselines = 0  # batches whose baseline costs the learner rolled out itself
        self.baseline_updated = False  # whether the last epoch end replaced the baseline policy
        self.numeric: dict[str, int] = {}  # skipped steps and refused weights, by reason

    # ------------------------------------------------------------------ one update
    def update(self, r: AdmittedBatch) -> StepStats:
        """The update from one admitted batch. The batch's baseline costs are used when they come
        from the current baseline policy; otherwise (none sent, or the baseline was updated since)
        the core rolls the baseline out itself. A skipped step leaves the version as it was.
        Batches from the wire (CPU) move to the core's device here."""
        admitted = r.admitted.to(self.device)
        batch = admitted.batch
        use = batch.baseline_cost if batch.baseline_version == self.baseline.updates else None
        if self.baseline.needs_rollout and use is None:
            self.recomputed_baselines += 1
        bl = self.baseline.from_rollout(batch.inst, batch.cost, use, batch.data_seed)
        s = update(self.policy, self.optimizer, batch.inst, batch.actions, batch.cost, bl, self.cfg.train.grad_clip,
                   h=r.h, behaviour_ll=None if r.behaviour_ll is None else r.behaviour_ll.to(self.device),
                   traj=admitted.traj, skip_first=self.cfg.multistart)
        s.lag = self.version - batch.policy_version
        if s.skipped:
            self.count(s.skipped)
            self.epoch_skips += 1
            log.warning("step skipped (%s) at version %d", s.skipped, self.version)
            return s
        self.version += 1
        self.epoch_steps += 1
        return s

    def baseline_ref(self) -> BaselineRef | None:
        """What the intake checks an actor's baseline episodes against; None when the baseline uses
        no rollout now (claims are then dropped)."""
        if not self.baseline.needs_rollout:
            return None
        return BaselineRef(self.baseline.frozen_policy(), self.baseline.updates, self.cfg.train.baseline_decode)

    def count(self, reason: str) -> None:
        self.numeric[reason] = self.numeric.get(reason, 0) + 1

    # ------------------------------------------------------------------ epochs
    def begin_epoch(self) -> float:
        """The epoch's learning rate set on the optimizer (and returned); its counters reset."""
        lr = learning_rate(self.cfg.train, self.epoch)
        for g in self.optimizer.param_groups:
            g["lr"] = lr
        self.epoch_skips = 0
        return lr

    def epoch_done(self) -> bool:
        """An epoch is `batches_per_epoch` batches that reached the update (taken or skipped)."""
        return self.epoch_steps + self.epoch_skips >= self.cfg.train.batches_per_epoch

    def end_epoch(self) -> float:
        """Norms recalibrated, then the baseline rule; returns the epoch's baseline win share."""
        win = self.baseline.win_share()
        self.policy.calibrate_norms(self.calib_set)
        self.baseline_updated = self.baseline.epoch_end(self.policy, self.epoch)
        return win

    def next_epoch(self) -> None:
        self.epoch += 1
        self.epoch_steps = 0

    def validate(self, inst: Instances | Sequence[Instances]) -> float:
        """Mean greedy cost of `inst` (one batch, or all the instances of several) under the current weights."""
        return float(greedy_costs(self.policy, [b.to(self.device) for b in as_sets(inst)]).mean())

    # ------------------------------------------------------------------ numeric state
    def weights_finite(self) -> bool:
        frozen = self.baseline.frozen_policy()
        return finite_module(self.policy) and (frozen is None or finite_module(frozen))

    def state_finite(self) -> bool:
        """The weights and the optimizer's moments finite (what a checkpoint may hold)."""
        return self.weights_finite() and finite_tree(self.optimizer.state_dict()["state"])

    def restore_weights(self, state: dict[str, Any]) -> None:
        """The weights, optimizer and baseline of a checkpoint (counters and version go on)."""
        self.policy.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.baseline.load_state_dict(state["baseline"])

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        return {
            "model": self.policy.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "baseline": self.baseline.state_dict(),
            "rng": {"torch": torch.get_rng_state()},
            "epoch": self.epoch,
            "epoch_steps": self.epoch_steps,
            "version": self.version,
            "numeric": dict(self.numeric),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.restore_weights(state)
        torch.set_rng_state(state["rng"]["torch"])
        self.epoch = int(state["epoch"])
        self.version = int(state["version"])
        self.epoch_steps = int(state.get("epoch_steps", 0))
        self.numeric = {str(k): int(v) for k, v in state.get("numeric", {}).items()}
