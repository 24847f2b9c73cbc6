"""Rollout sources: where the learner's batches come from, behind one interface.

The trainer's one loop (learner/trainer.py `Trainer.run`) asks its source for the next admitted
batch, hands it to the learner core's update and tells the source what came of it. Two sources:

- :class:`InProcessActor` (serial runs): samples each batch with the current weights in this
  process and passes it through the same intake as an actor's batch (learner/intake.py: the
  routes replayed through the env, the costs recomputed);
- :class:`learner.distributed.ZenohSource` (distributed runs): the actors' batches over Zenoh,
  weights and acknowledgements published back.

Fused encode (serial): the in-process actor encodes the batch once with gradients, samples from
the detached embeddings and hands the embeddings to the update, which then does not encode again
(benchmarks/train_throughput.py --encode separate measures what this saves).
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any, Protocol

import torch
from tqdm import tqdm

from common.config import Config
from common.device import resolve_device
from common.vrp import stream_seed
from common.vrp.env import Instances
from common.vrp.generate import training_batch, training_starts
from common.wire.messages import RolloutBatch
from common.wire.protocol import Stream
from learner.core import AdmittedBatch, LearnerCore, StepStats
from learner.intake import Intake, Rejected

log = logging.getLogger(__name__)


class RolloutSource(Protocol):
    def open(self, core: LearnerCore) -> None:
        """Start producing for `core` (whose state, a resumed one included, is final by now)."""

    def next(self) -> AdmittedBatch | None:
        """The next admitted batch, or None when none is ready yet (the loop asks again)."""

    def stopped(self) -> bool:
        """Whether the run was asked to stop (a signal): the loop ends and checkpoints."""

    def after_step(self, r: AdmittedBatch, s: StepStats) -> None:
        """The core updated (or skipped) on `r`."""

    def after_epoch(self) -> None:
        """An epoch ended (norms recalibrated, the baseline rule applied, validated)."""

    def epoch_extra(self) -> dict[str, Any]:
        """The source's columns of the epoch's metrics row (dropped and rejected batches)."""

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...

    def close(self) -> None: ...


class InProcessActor:
    """The serial run's actor: batch b of epoch e is drawn from data seed (seed, DATA, e, b) and
    sampled with the current weights; every batch passes the intake."""

    def __init__(self, cfg: Config, progress: bool = False, fused: bool = True,
                 stop: threading.Event | None = None) -> None:
        self.cfg = cfg
        self.stop = stop  # set (by a signal handler): the loop ends after the current step
        self.fused = fused
        self.progress = progress
        self.intake = Intake(cfg, max_lag=cfg.train.max_policy_lag)
        self.device = resolve_device(cfg.train.device)
        # the sampler lives where the model samples (a CUDA run draws other routes than a CPU run)
        self.sampler = torch.Generator(self.device).manual_seed(stream_seed(cfg.train.seed, Stream.DATA, -1))
        self._core: LearnerCore | None = None
        self._bar: Any = None
        self._epoch = -1
        self._drawn = 0  # batches drawn this epoch
        self._failures = 0  # consecutive batches the intake refused

    def open(self, core: LearnerCore) -> None:
        self._core = core

    def stopped(self) -> bool:
        return self.stop is not None and self.stop.is_set()

    def next(self) -> AdmittedBatch | None:
        core = self._core
        assert core is not None, "open() first"
        t = self.cfg.train
        if core.epoch != self._epoch:  # a new epoch (or a resumed one, part done)
            self._epoch, self._drawn = core.epoch, core.epoch_steps
            if self._bar is not None:
                self._bar.close()
            self._bar = tqdm(total=t.batches_per_epoch, initial=self._drawn, desc=f"epoch {core.epoch}",
                             disable=not self.progress, leave=False)
        seed = stream_seed(t.seed, Stream.DATA, core.epoch, self._drawn)
        self._drawn += 1
        started = time.perf_counter()  # the batch's time includes drawing its instances
        try:
            r = self.sample(core, training_batch(self.cfg, seed, self.device), seed, started)
        except Rejected as exc:
            # our own batch refused: a bug of the policy or the env, not of a peer; counted, and the
            # run stops rather than loop on it
            self._failures += 1
            log.error("the in-process batch failed the intake (%s): skipped", exc)
            if self._failures >= t.batches_per_epoch:
                raise RuntimeError(f"{self._failures} in-process batches in a row failed the intake: {exc}") from exc
            return None
        self._failures = 0
        return r

    def sample(self, core: LearnerCore, inst: Instances, data_seed: int, started: float) -> AdmittedBatch:
        """One batch sampled with the core's current weights and admitted by the intake (Rejected
        otherwise); fused: encoded once with gradients, the embeddings handed to the update."""
        policy = core.policy
        policy.train()
        h = policy.encode(inst) if self.fused else None
        with torch.no_grad():
            roll = policy.decode(inst, "sample", self.sampler, h=None if h is None else h.detach(),
                                 first=training_starts(core.cfg, data_seed, inst), count_first=False)
        batch = RolloutBatch(actor="serial", incarnation=0, seq=0, policy_version=core.version, baseline_version=None,
                             inst=inst, actions=roll.actions, cost=roll.cost, log_likelihood=roll.log_likelihood,
                             baseline_cost=None, data_seed=data_seed)
        return AdmittedBatch(self.intake.check(batch), started, h=h)

    def after_step(self, r: AdmittedBatch, s: StepStats) -> None:
        if self._bar is not None:
            self._bar.update(1)
            self._bar.set_postfix(cost=f"{s.cost:.3f}", bl=f"{s.baseline_cost:.3f}")

    def after_epoch(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def epoch_extra(self) -> dict[str, Any]:
        return {}

    def state_dict(self) -> dict[str, Any]:
        return {"sampler": self.sampler.get_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if "sampler" in state:
            self.sampler.set_state(state["sampler"])

    def close(self) -> None:
        self.after_epoch()
