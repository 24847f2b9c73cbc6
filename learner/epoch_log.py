"""The epoch log: one metrics row per epoch, to metrics.csv, Rerun and the run's PNGs.

The rows are kept in memory (and in every checkpoint, so a resumed run rewrites metrics.csv
from them); a write that fails (disk full) is logged and counted, the previous file stays
intact and the next epoch writes again. Costs of km presets (japan-proxy) get km columns.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from pathlib import Path
from typing import Any

import torch

from common.config import Config
from common.model.policy import AttentionModel
from common.plots import plot_curves, plot_routes
from common.rerun_log import Recorder
from common.vrp.env import Instances
from common.vrp.generate import km_per_unit
from learner.core import StepStats
from learner.reinforce import learning_rate
from learner.runfiles import read_metrics, write_metrics

log = logging.getLogger(__name__)

METRICS = ["epoch", "version", "cost", "baseline_cost", "win_rate", "loss", "lr", "grad_norm",
           "baseline_updates", "val_cost", "instances_per_s", "epoch_s", "importance", "policy_lag",
           "accepted_batches", "dropped_batches", "advantage_std", "grad_norm_max", "cost_km", "val_cost_km",
           "rejected_batches", "skipped_steps"]


class EpochLog:
    def __init__(self, cfg: Config, run_dir: Path, recorder: Recorder, show: Instances) -> None:
        self.cfg = cfg
        self.run_dir = run_dir
        self.recorder = recorder
        self.show = show  # the instances whose greedy routes are drawn each epoch
        self.km = km_per_unit(cfg.problem) if cfg.problem.source == "japan-proxy" else None
        self.rows: list[dict[str, Any]] = []  # every epoch's row
        self.best: dict[str, float] = {}  # {"version", "val_cost"} of the best epoch so far
        self.write_failures = 0
        self.metrics_behind = False  # the last metrics.csv write failed: the file lacks rows the run has
        self._t0 = self._t_last = time.perf_counter()
        self._stats: list[StepStats] = []
        self._episodes = 0
        # the epoch in progress before a resume (its steps, training and wall seconds): a resumed
        # epoch's row covers all of its steps, not only those after the checkpoint
        self._prior_train_s = self._prior_wall_s = 0.0

    # ------------------------------------------------------------------ within an epoch
    def begin(self, started: float, new_epoch: bool = True) -> None:
        """The epoch's clock (re)started at `started` (perf_counter): a new epoch, or (`new_epoch`
        False) the rest of one a checkpoint carried part of."""
        self._t0 = started
        self._t_last = started
        if new_epoch:
            self._stats = []
            self._episodes = 0
            self._prior_train_s = self._prior_wall_s = 0.0

    def step(self, s: StepStats, episodes: int, version: int) -> None:
        self._stats.append(s)
        self._episodes += episodes
        self._t_last = time.perf_counter()  # instances/s counts the epoch's training time only
        self.recorder.scalars("train/step", {"cost": s.cost, "baseline_cost": s.baseline_cost, "loss": s.loss,
                                             "grad_norm": s.grad_norm, "importance": s.importance,
                                             "policy_lag": s.lag}, version, grouped=True)

    # ------------------------------------------------------------------ the epoch's row
    def row(self, epoch: int, version: int, val: float, win: float, baseline_updates: int, skipped: int,
            extra: dict[str, Any]) -> dict[str, Any]:
        """The epoch's metrics row from its steps; `extra` (the rollout source's counts) overrides."""
        stats = self._stats
        train_s = max(self._prior_train_s + self._t_last - self._t0, 1e-9)  # up to the last step: no epoch end
        n = max(1, len(stats))

        def mean(name: str) -> float:
            return sum(getattr(s, name) for s in stats) / n if stats else float("nan")

        cost = mean("cost")
        return {
            "epoch": epoch, "version": version, "cost": cost, "baseline_cost": mean("baseline_cost"),
            "win_rate": win, "loss": mean("loss"), "lr": learning_rate(self.cfg.train, epoch),
            "grad_norm": mean("grad_norm"), "baseline_updates": baseline_updates, "val_cost": val,
            "instances_per_s": self._episodes / train_s, "epoch_s": self._prior_wall_s + time.perf_counter() - self._t0,
            "importance": mean("importance"),
            "policy_lag": mean("lag"), "accepted_batches": len(stats), "dropped_batches": 0,
            "advantage_std": mean("advantage_std"),
            "grad_norm_max": max((s.grad_norm for s in stats), default=float("nan")),
            # km presets (japan-proxy): the costs in km too; None (blank in the csv) for unit-square sources
            "cost_km": None if self.km is None else cost * self.km,
            "val_cost_km": None if self.km is None else val * self.km,
            "rejected_batches": 0, "skipped_steps": skipped, **extra,
        }

    def add(self, row: dict[str, Any], policy: AttentionModel) -> None:
        """The row kept, the best epoch updated, Rerun and metrics.csv written."""
        self.log_epoch(row, policy)
        val = row["val_cost"]
        if math.isfinite(val) and (not self.best or val < self.best["val_cost"]):
            self.best = {"version": row["version"], "val_cost": val}
        self.rows.append(row)
        self.write_metrics()
        log.info("epoch %d: cost %.4f baseline %.4f val %.4f (%.0f inst/s)", row["epoch"], row["cost"],
                 row["baseline_cost"], row["val_cost"], row["instances_per_s"])

    # ------------------------------------------------------------------ outputs
    def write_metrics(self) -> bool:
        """metrics.csv from every row so far (atomically); False, logged and counted, when it fails."""
        try:
            write_metrics(self.run_dir / "metrics.csv", self.rows, METRICS)
            self.metrics_behind = False
            return True
        except OSError as exc:
            self.metrics_behind = True
            self.write_failures += 1
            log.error("metrics.csv not updated (%s); the previous file is intact, the next epoch retries",
                      exc.strerror or exc)
            return False

    @torch.no_grad()
    def log_epoch(self, row: dict[str, Any], policy: AttentionModel) -> None:
        """Rerun: the epoch's curves, the greedy routes of the shown instances, attention of the first."""
        r = self.recorder
        if not r.enabled:
            return
        version = row["version"]
        r.scalars("train", {k: v for k, v in row.items() if k not in ("epoch", "version")}, version, grouped=True)
        policy.eval()
        out = policy.decode(self.show, "greedy")
        for i in range(self.show.batch_size):
            r.route(f"routes/{i}", self.show.locs[i], self.show.demand[i], float(self.show.capacity[i]),
                    out.actions[i], float(out.cost[i]), version, self.show.split)
        first = self.show.index(slice(0, 1))
        h, g = policy.encode_start(first), policy.distance_terms(first)
        for k, layer in enumerate(policy.encoder_layers()):
            r.attention(k, torch.softmax(layer.mha.compatibility(h, g), -1)[0], layer.mha.head_kinds(), version)
            h = layer(h, g)
        policy.train()

    def write_plots(self, policy: AttentionModel, epochs_done: int, version: int) -> None:
        """curves.png and routes.png in the run folder (matplotlib)."""
        plot_curves(self.run_dir)
        policy.eval()
        with torch.no_grad():
            out = policy.decode(self.show, "greedy")
        policy.train()
        s = self.show
        plot_routes(self.run_dir / "routes.png", s.locs, s.demand, s.capacity, out.actions, out.cost, s.split,
                    f"{self.run_dir.name}: greedy routes after epoch {epochs_done - 1} (metrics.csv numbering), "
                    f"version {version}")

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        partial = {"steps": [dataclasses.asdict(s) for s in self._stats], "episodes": self._episodes,
                   "train_s": self._prior_train_s + self._t_last - self._t0,
                   "wall_s": self._prior_wall_s + time.perf_counter() - self._t0}
        return {"metrics": list(self.rows), "best": dict(self.best), "epoch_partial": partial}

    def load_state_dict(self, state: dict[str, Any], epochs_done: int, epoch_steps: int = 0) -> None:
        """The rows and best epoch of a checkpoint and, when it was taken within an epoch
        (`epoch_steps` > 0), that epoch's steps and seconds so far."""
        self.best = dict(state.get("best", {}))
        partial = state.get("epoch_partial") or {}
        if epoch_steps > 0 and partial.get("steps"):
            self._stats = [StepStats(**s) for s in partial["steps"]]
            self._episodes = int(partial["episodes"])
            self._prior_train_s, self._prior_wall_s = float(partial["train_s"]), float(partial["wall_s"])
        if "metrics" in state:
            self.rows = [dict(r) for r in state["metrics"]]
        else:  # a checkpoint from before rows were kept in it: the file's rows of earlier epochs
            self.rows = [r for r in read_metrics(self.run_dir / "metrics.csv") if int(r["epoch"]) < epochs_done]
