"""The learner's training state and its update, for serial runs and for the distributed learner.

Serial step (the learner with an in-process actor, no network): encode the batch once (with
gradients); sample routes from the detached embeddings (no graph through the decoder loop); the
batch passes the same intake as an actor's (learner/intake.py: the routes replayed through the
env, the costs recomputed); greedy-roll the baseline policy; evaluate the sampled routes'
log-likelihood with teacher forcing, all decoder steps at once, and step Adam. The sampled and
teacher-forced log-likelihoods are the same quantity (tested).

Numeric guards: a step whose loss or gradient norm is not finite is skipped and counted
(`skipped_steps`); weights that are not finite are never checkpointed (nor published by the
distributed learner): the trainer restores the newest intact checkpoint's weights instead.
A checkpoint or metrics write that fails (disk full) is logged and counted; nothing written
before is touched, and the next epoch writes again.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from common.config import Config, config_from_dict
from common.model.policy import AttentionModel
from common.plots import plot_curves, plot_routes
from common.rerun_log import Recorder
from common.vrp import generate, stream_seed
from common.vrp.env import Instances, Trajectory
from common.vrp.generate import km_per_unit
from common.wire.messages import RolloutBatch
from common.wire.protocol import Stream
from learner.baselines import Baseline, ExponentialBaseline, RolloutBaseline, WarmupBaseline
from learner.checkpoint import load_checkpoint, load_checkpoint_with_path, remove_stale_temps, save_checkpoint
from learner.intake import Admitted, Intake, Rejected, finite_module, finite_tree
from learner.reinforce import importance_weights, learning_rate, reinforce_loss
from learner.runfiles import RunLock, read_metrics, write_metrics

log = logging.getLogger(__name__)

METRICS = ["epoch", "version", "cost", "baseline_cost", "win_rate", "loss", "lr", "grad_norm",
           "baseline_updates", "val_cost", "instances_per_s", "epoch_s", "importance", "policy_lag",
           "accepted_batches", "dropped_batches", "advantage_std", "grad_norm_max", "cost_km", "val_cost_km",
           "rejected_batches", "skipped_steps"]



def build_baseline(cfg: Config, policy: AttentionModel) -> Baseline:
    t = cfg.train
    if t.baseline == "exponential":
        return ExponentialBaseline(t.exp_beta)

    def held(k: int) -> Instances:
        return generate(cfg.problem, t.ttest_size, stream_seed(t.seed, Stream.HELD, k))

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
    importance: float = 1.0
    lag: int = 0
    advantage_std: float = 0.0
    skipped: str = ""  # why the step was not taken ("nonfinite_loss", "nonfinite_grad", a rejection), or ""


def update(policy: AttentionModel, optimizer: torch.optim.Optimizer, inst: Instances, actions: torch.Tensor,
           cost: torch.Tensor, baseline_cost: torch.Tensor, grad_clip: float, h: torch.Tensor | None = None,
           behaviour_ll: torch.Tensor | None = None, traj: Trajectory | None = None) -> StepStats:
    """The learner's update: the routes' log-likelihood under the current weights (teacher forcing,
    all steps at once), REINFORCE against the baseline costs, truncated importance weights when the
    routes came from an older policy version (`behaviour_ll`), gradient clipping, one Adam step.
    A non-finite loss or gradient norm skips the step (no Adam update; `skipped` says why)."""
    policy.train()
    ll = policy.evaluate(inst, actions, h=h, traj=traj)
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


def reinforce_step(policy: AttentionModel, optimizer: torch.optim.Optimizer, inst: Instances,
                   baseline: Callable[[Instances, torch.Tensor], torch.Tensor], sampler: torch.Generator,
                   grad_clip: float, intake: Intake | None = None, data_seed: int = -1) -> StepStats:
    """One serial REINFORCE step (the in-process actor and the learner in one): encode once with
    gradients, sample routes from the detached embeddings, pass the batch through the learner's
    intake (when given: the same checks as an actor's batch, the cost replayed), `baseline(inst,
    cost)`, update."""
    policy.train()
    h = policy.encode(inst)
    with torch.no_grad():
        roll = policy.decode(inst, "sample", sampler, h=h.detach())
    cost, traj = roll.cost, None
    if intake is not None:
        batch = RolloutBatch("serial", 0, 0, 0, None, inst, roll.actions, roll.cost, roll.log_likelihood, None,
                             data_seed)
        try:
            admitted = intake.check(batch)
        except Rejected as exc:
            log.error("the in-process batch failed the intake (%s): step skipped", exc)
            return StepStats(float("nan"), float("nan"), float("nan"), 0.0, skipped=exc.reason)
        cost, traj = admitted.batch.cost, admitted.traj
    bl = baseline(inst, cost)
    return update(policy, optimizer, inst, roll.actions, cost, bl, grad_clip, h=h, traj=traj)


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
    epoch_steps: int = 0
    recomputed_baselines: int = 0
    baseline_updated: bool = False
    extra_state: dict[str, Any] = field(default_factory=dict)
    recorder: Recorder = field(default_factory=Recorder)
    metrics_rows: list[dict[str, Any]] = field(default_factory=list)  # every epoch's row, kept in checkpoints
    numeric: dict[str, int] = field(default_factory=dict)  # skipped steps and refused weights, by reason
    write_failures: int = 0
    best: dict[str, float] = field(default_factory=dict)  # {"version", "val_cost"} of the best epoch so far
    resumed_from: Path | None = None  # the checkpoint a resumed trainer was loaded from
    val_set: Instances | None = None  # the validation set (default: drawn from the run's seed)

    def __post_init__(self) -> None:
        torch.manual_seed(stream_seed(self.cfg.train.seed, Stream.INIT))
        self.policy = AttentionModel(self.cfg)
        self.optimizer = torch.optim.Adam(self.policy.parameters(), lr=self.cfg.train.lr)
        self.sampler = torch.Generator().manual_seed(stream_seed(self.cfg.train.seed, Stream.DATA, -1))
        if self.val_set is None:
            self.val_set = generate(self.cfg.problem, self.cfg.train.val_size,
                                    stream_seed(self.cfg.train.seed, Stream.VAL))
        self.calib_set = generate(self.cfg.problem, max(self.cfg.train.batch_size, 512),
                                  stream_seed(self.cfg.train.seed, Stream.CALIB))
        self.policy.calibrate_norms(self.calib_set)
        self.baseline = build_baseline(self.cfg, self.policy)
        self.run_dir = Path(self.run_dir)
        self.km = km_per_unit(self.cfg.problem) if self.cfg.problem.source == "japan-proxy" else None
        self.show = self.val_set.index(slice(0, min(4, self.val_set.batch_size)))  # routes shown each epoch
        self.intake = Intake(self.cfg, max_lag=self.cfg.train.max_policy_lag)
        self._lock = RunLock(self.run_dir)
        self._epoch_skips = 0

    # ------------------------------------------------------------------ one step
    def step(self, inst: Instances, data_seed: int = -1) -> StepStats:
        s = reinforce_step(self.policy, self.optimizer, inst, self.baseline.eval, self.sampler,
                           self.cfg.train.grad_clip, self.intake, data_seed)
        if not self._count_skip(s):
            self.version += 1
        return s

    def _count_skip(self, s: StepStats) -> bool:
        if not s.skipped:
            return False
        self.numeric[s.skipped] = self.numeric.get(s.skipped, 0) + 1
        self._epoch_skips += 1
        log.warning("step skipped (%s) at version %d", s.skipped, self.version)
        return True

    def batch_seed(self, epoch: int, b: int) -> int:
        return stream_seed(self.cfg.train.seed, Stream.DATA, epoch, b)

    @torch.no_grad()
    def validate(self) -> float:
        val = self.val_set
        assert val is not None  # set in __post_init__
        self.policy.eval()
        costs = [self.policy.decode(val.index(slice(i, i + 1024)), "greedy").cost
                 for i in range(0, val.batch_size, 1024)]
        self.policy.train()
        return float(torch.cat(costs).mean())

    # ------------------------------------------------------------------ epochs
    def apply(self, admitted: Admitted) -> StepStats:
        """The learner's update from an actor's batch that passed the intake (distributed mode).

        The actor's baseline costs are used when they come from the current baseline policy;
        otherwise (the baseline was updated since) the learner recomputes them. A skipped step
        (non-finite loss or gradient) leaves the version and the epoch's step count as they were."""
        batch = admitted.batch
        use = batch.baseline_cost if batch.baseline_version == self.baseline.updates else None
        if self.baseline.needs_rollout and use is None:
            self.recomputed_baselines += 1
        bl = self.baseline.from_rollout(batch.inst, batch.cost, use)
        s = update(self.policy, self.optimizer, batch.inst, batch.actions, batch.cost, bl, self.cfg.train.grad_clip,
                   behaviour_ll=batch.log_likelihood, traj=admitted.traj)
        s.lag = self.version - batch.policy_version
        if self._count_skip(s):
            return s
        self.version += 1
        self.epoch_steps += 1
        return s

    def begin_epoch(self) -> float:
        lr = learning_rate(self.cfg.train, self.epoch)
        for g in self.optimizer.param_groups:
            g["lr"] = lr
        self._epoch_t0 = time.perf_counter()
        self._epoch_stats: list[StepStats] = []
        self._epoch_episodes = 0
        self._epoch_skips = 0
        return lr

    def record(self, s: StepStats, episodes: int) -> None:
        if s.skipped:
            return
        self._epoch_stats.append(s)
        self._epoch_episodes += episodes
        self.recorder.scalars("train/step", {"cost": s.cost, "baseline_cost": s.baseline_cost, "loss": s.loss,
                                             "grad_norm": s.grad_norm, "importance": s.importance,
                                             "policy_lag": s.lag}, self.version)

    def end_epoch(self, extra: dict[str, Any] | None = None) -> dict[str, Any]:
        """Epoch bookkeeping: norms recalibrated, the baseline rule, validation, one metrics row."""
        stats = self._epoch_stats
        train_s = time.perf_counter() - self._epoch_t0
        win = self.baseline.win_share()
        self.policy.calibrate_norms(self.calib_set)
        self.baseline_updated = self.baseline.epoch_end(self.policy, self.epoch)
        val = self.validate()
        n = max(1, len(stats))
        cost = sum(s.cost for s in stats) / n
        row = {
            "epoch": self.epoch,
            "version": self.version,
            "cost": cost,
            "baseline_cost": sum(s.baseline_cost for s in stats) / n,
            "win_rate": win,
            "loss": sum(s.loss for s in stats) / n,
            "lr": learning_rate(self.cfg.train, self.epoch),
            "grad_norm": sum(s.grad_norm for s in stats) / n,
            "baseline_updates": self.baseline.updates,
            "val_cost": val,
            "instances_per_s": self._epoch_episodes / train_s,
            "epoch_s": time.perf_counter() - self._epoch_t0,
            "importance": sum(s.importance for s in stats) / n,
            "policy_lag": sum(s.lag for s in stats) / n,
            "accepted_batches": len(stats),
            "dropped_batches": 0,
            "advantage_std": sum(s.advantage_std for s in stats) / n,
            "grad_norm_max": max((s.grad_norm for s in stats), default=0.0),
            # km presets (japan-proxy): the costs in km too; None (blank in the csv) for unit-square sources
            "cost_km": None if self.km is None else cost * self.km,
            "val_cost_km": None if self.km is None else val * self.km,
            "rejected_batches": 0,
            "skipped_steps": self._epoch_skips,
            **(extra or {}),
        }
        self.log_epoch(row)
        self.epoch += 1
        self.epoch_steps = 0
        if math.isfinite(val) and (not self.best or val < self.best["val_cost"]):
            self.best = {"version": self.version, "val_cost": val}
        self.metrics_rows.append(row)
        self.write_metrics()
        self.save()
        log.info("epoch %d: cost %.4f baseline %.4f val %.4f (%.0f inst/s)", row["epoch"], row["cost"],
                 row["baseline_cost"], row["val_cost"], row["instances_per_s"])
        return row

    @torch.no_grad()
    def log_epoch(self, row: dict[str, Any]) -> None:
        """Rerun: the epoch's curves, the greedy routes of the shown instances, attention of the first."""
        r = self.recorder
        if not r.enabled:
            return
        r.scalars("train", {k: v for k, v in row.items() if k not in ("epoch", "version")}, self.version)
        self.policy.eval()
        out = self.policy.decode(self.show, "greedy")
        for i in range(self.show.batch_size):
            r.route(f"routes/{i}", self.show.locs[i], self.show.demand[i], float(self.show.capacity[i]),
                    out.actions[i], float(out.cost[i]), self.version, self.show.split)
        h = self.policy.encode_start(self.show.index(slice(0, 1)))
        for k, layer in enumerate(self.policy.encoder_layers()):
            r.attention(k, torch.softmax(layer.mha.compatibility(h), -1)[0], layer.mha.head_kinds(), self.version)
            h = layer(h)
        self.policy.train()

    def write_plots(self) -> None:
        """curves.png and routes.png in the run folder (matplotlib)."""
        plot_curves(self.run_dir)
        self.policy.eval()
        with torch.no_grad():
            out = self.policy.decode(self.show, "greedy")
        self.policy.train()
        s = self.show
        plot_routes(self.run_dir / "routes.png", s.locs, s.demand, s.capacity, out.actions, out.cost, s.split,
                    f"{self.run_dir.name}: greedy routes after epoch {self.epoch}, version {self.version}")

    def train_epoch(self) -> dict[str, Any]:
        """One serial epoch: the in-process actor samples each batch, the learner updates."""
        t = self.cfg.train
        self.begin_epoch()
        bar = tqdm(range(t.batches_per_epoch), desc=f"epoch {self.epoch}", disable=not self.progress, leave=False)
        for b in bar:
            seed = self.batch_seed(self.epoch, b)
            s = self.step(generate(self.cfg.problem, t.batch_size, seed), seed)
            self.record(s, t.batch_size)
            bar.set_postfix(cost=f"{s.cost:.3f}", bl=f"{s.baseline_cost:.3f}")
        return self.end_epoch()

    def run(self, epochs: int | None = None) -> list[dict[str, Any]]:
        """Train until `epochs` epochs are done in total (default: the config's), checkpointing each."""
        total = self.cfg.train.epochs if epochs is None else epochs
        self.open_run()
        try:
            rows = []
            while self.epoch < total:
                rows.append(self.train_epoch())
            if rows:
                try:
                    self.write_plots()
                except OSError as exc:
                    log.error("curves.png / routes.png not written: %s", exc.strerror or exc)
            return rows
        finally:
            self.close_run()

    def open_run(self) -> None:
        """Take the run folder: its lock (a second learner is refused), stale temp files removed,
        config.toml written once."""
        self._lock.acquire()
        removed = remove_stale_temps(self.run_dir) + remove_stale_temps(self.run_dir / "checkpoints")
        if removed:
            log.info("removed %d temp file(s) left by an interrupted write", removed)
        path = self.run_dir / "config.toml"
        if not path.exists():
            path.write_text(self.cfg.to_toml())
        if self.resumed_from is not None:  # rows of epochs after the checkpoint (a crash in between) go
            self.write_metrics()

    def close_run(self) -> None:
        self._lock.release()

    def write_metrics(self) -> bool:
        """metrics.csv from every row so far (atomically); False, logged and counted, when it fails."""
        try:
            write_metrics(self.run_dir / "metrics.csv", self.metrics_rows, METRICS)
            return True
        except OSError as exc:
            self.write_failures += 1
            log.error("metrics.csv not updated (%s); the previous file is intact, the next epoch retries",
                      exc.strerror or exc)
            return False

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        return {
            "model": self.policy.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "baseline": self.baseline.state_dict(),
            "rng": {"sampler": self.sampler.get_state(), "torch": torch.get_rng_state()},
            "epoch": self.epoch,
            "epoch_steps": self.epoch_steps,
            "version": self.version,
            "config": self.cfg.to_dict(),
            "extra": self.extra_state,
            "metrics": list(self.metrics_rows),
            "best": dict(self.best),
            "numeric": dict(self.numeric),
        }

    def weights_finite(self) -> bool:
        frozen = self.baseline.frozen_policy()
        return finite_module(self.policy) and (frozen is None or finite_module(frozen))

    def save(self) -> Path | None:
        """A checkpoint of the current state, or None when it was refused (non-finite weights: the
        newest intact checkpoint's weights are restored) or failed to write (logged, counted)."""
        if not self.weights_finite() or not finite_tree(self.optimizer.state_dict()["state"]):
            self.refuse_nonfinite("checkpoint")
            return None
        try:
            return save_checkpoint(self.run_dir / "checkpoints", self.version, self.state_dict(),
                                   protect=[int(self.best["version"])] if self.best else [])
        except OSError as exc:
            self.write_failures += 1
            log.error("checkpoint of version %d not written (%s); the earlier checkpoints are intact",
                      self.version, exc.strerror or exc)
            return None

    def refuse_nonfinite(self, what: str) -> None:
        """Non-finite weights must reach no checkpoint and no publication: count, and restore the
        newest intact checkpoint's weights, optimizer and baseline (counters and version go on)."""
        self.numeric["nonfinite_weights"] = self.numeric.get("nonfinite_weights", 0) + 1
        state, path = load_checkpoint_with_path(self.run_dir)
        log.error("non-finite weights at version %d: no %s; restored the weights of %s", self.version, what,
                  path.name)
        self.policy.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.baseline.load_state_dict(state["baseline"])

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.policy.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.baseline.load_state_dict(state["baseline"])
        self.sampler.set_state(state["rng"]["sampler"])
        torch.set_rng_state(state["rng"]["torch"])
        self.epoch = int(state["epoch"])
        self.version = int(state["version"])
        self.epoch_steps = int(state.get("epoch_steps", 0))
        self.extra_state = dict(state.get("extra", {}))
        self.best = dict(state.get("best", {}))
        self.numeric = {str(k): int(v) for k, v in state.get("numeric", {}).items()}
        if "metrics" in state:
            self.metrics_rows = [dict(r) for r in state["metrics"]]
        else:  # a checkpoint from before rows were kept in it: the file's rows of earlier epochs
            self.metrics_rows = [r for r in read_metrics(self.run_dir / "metrics.csv") if int(r["epoch"]) < self.epoch]

    @classmethod
    def resume(cls, run_dir: str | Path, progress: bool = True, overrides: dict[str, Any] | None = None,
               recorder_for: Callable[[Config], Recorder] | None = None) -> Trainer:
        """Continue a run from its newest intact checkpoint (same config, RNG, optimizer and
        baseline); metrics.csv is rewritten from the rows the checkpoint holds. `recorder_for`
        makes the Rerun recorder once the run's configuration is known."""
        run_dir = Path(run_dir)
        state, path = load_checkpoint_with_path(run_dir)
        data = state["config"]
        if overrides:
            data = {**data, "train": {**data["train"], **overrides}}
        cfg = config_from_dict(data)
        trainer = cls(cfg, run_dir, progress, recorder=recorder_for(cfg) if recorder_for else Recorder())
        trainer.load_state_dict(state)
        trainer.resumed_from = path
        return trainer


def attention_paths(cfg: Config) -> list[str]:
    """The `attention/...` entity paths the trainer logs (for the viewer's blueprint): per encoder
    layer, the classical heads then the quantum heads (MultiHeadAttention.head_kinds)."""
    kinds = ["classical"] * cfg.model.classical_heads + ["quantum"] * cfg.model.quantum_heads
    return [f"layer{k}/{h:02d}-{kind}" for k in range(cfg.model.encoder_layers) for h, kind in enumerate(kinds)]


def policy_from_checkpoint(path: str | Path, compile_decoder: bool | None = None
                           ) -> tuple[AttentionModel, Config, dict[str, Any]]:
    """(policy in eval mode, config, state) of a checkpoint; `compile_decoder` overrides the
    training run's choice (compiling pays off only for many instances)."""
    state = load_checkpoint(path)
    cfg = config_from_dict(state["config"])
    if compile_decoder is not None:
        cfg.train.compile_decoder = compile_decoder
    policy = AttentionModel(cfg)
    policy.load_state_dict(state["model"])
    policy.eval()
    return policy, cfg, state
