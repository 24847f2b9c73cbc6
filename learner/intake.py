"""The learner's one intake: every rollout batch, serial or distributed, enters here.

`Intake.admit(payload, key, version)` (distributed) and `Intake.check(batch)` (serial, the
in-process actor's batch) run the same checks, in this order, and name the first that fails:

    unauthenticated  the run tag is missing or wrong (common/wire/auth.py)
    garbled          not a well-formed rollout message (types, shapes, finiteness; messages.py)
    wrong_actor      the actor id inside differs from the key it came on
    wrong_problem    node count, split flag or batch size not this run's
    wrong_data       the data seed is not the one of (run, actor, incarnation, seq) that the
                     learner derives (`actor_data_seed`; distributed batches), or the instances
                     are not those of the seed under this run's distribution (the learner
                     regenerates them, `training_batch`, in the group baseline's groups too): an
                     actor can neither choose nor repeat its data, nor bias the groups
    too_long         more steps than any feasible route of these instances can take
    infeasible       a route breaks the env's rules or does not finish (replayed through the env)
    cost_mismatch    the claimed cost differs from the replayed one
    baseline_range   a baseline cost outside what any feasible route of the instance can cost
    likelihood_range a claimed log-likelihood no route can have under any weights of this model:
                     above 0, or below steps x (2 x tanh_clip + log N), the least a step's
                     clipped logits allow (the claim sets the truncated importance weight, which
                     a forged -1e9 would force to 1)
    internal         anything unexpected (logged with its traceback; never raised)

with `duplicate` (this (actor, incarnation, seq) was handled before: looked up right after
decoding, so a replay costs no replay of its routes) and, for an admitted batch, `stale` (policy
version too old or from the future). A sequence number is marked handled only once the batch
passed every check, so a rejected forgery cannot burn a genuine actor's number.
The learner trains on the replayed costs, never on the claimed ones; the replay's trajectory is
handed on to the update, which would otherwise replay the routes again (so the check is nearly
free: benchmarks/intake_cost.py). No exception leaves `admit`; each rejection is one log line and
a counter by reason (metrics.csv `rejected_batches`, learner_stats.json `rejected`).
"""

from __future__ import annotations

import logging
import math
import time
from collections import defaultdict
from dataclasses import dataclass, field, replace
from typing import Any

import torch

from common.config import Config
from common.model.policy import max_steps
from common.vrp.env import Instances, Trajectory, replay
from common.vrp.generate import actor_data_seed, training_batch
from common.wire import keys
from common.wire.auth import RunAuth
from common.wire.messages import RolloutBatch, WireError
from common.wire.protocol import ack_key

log = logging.getLogger(__name__)

REASONS = ("unauthenticated", "garbled", "wrong_actor", "wrong_problem", "wrong_data", "too_long", "infeasible",
           "cost_mismatch", "baseline_range", "likelihood_range", "internal")
COST_RTOL = 1e-4  # the wire carries costs as float32


class Rejected(Exception):
    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason, self.detail = reason, detail


@dataclass
class Admitted:
    """A batch that passed the intake: its cost is the replayed one; `traj` the replay."""

    batch: RolloutBatch
    traj: Trajectory

    def to(self, device: torch.device) -> Admitted:
        if self.batch.cost.device == device:
            return self
        return Admitted(self.batch.to(device), self.traj.to(device))


@dataclass
class Verdict:
    outcome: str  # "accepted", "stale", "duplicate", or a rejection reason
    admitted: Admitted | None = None
    source: str = ""


@dataclass
class Intake:
    cfg: Config
    auth: RunAuth = field(default_factory=lambda: RunAuth(None))
    max_lag: int = 4
    rejected: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    duplicates: int = 0
    stale: int = 0
    seen: dict[str, set[int]] = field(default_factory=lambda: defaultdict(set))
    time_s: float = 0.0
    calls: int = 0

    # ------------------------------------------------------------------ distributed: bytes from the network
    def admit(self, payload: bytes, key: str, version: int) -> Verdict:
        """Judge one payload received on `key` while the learner is at `version`. Never raises."""
        t0 = time.perf_counter()
        try:
            return self._admit(payload, key, version)
        except Rejected as exc:
            self.rejected[exc.reason] += 1
            log.warning("rejected a rollout batch on %s (%d bytes): %s", key, len(payload), exc)
            return Verdict(exc.reason)
        except Exception as exc:  # a bug of ours must not stop the learner either
            self.rejected["internal"] += 1
            log.exception("rejected a rollout batch on %s: internal error %s", key, type(exc).__name__)
            return Verdict("internal")
        finally:
            self.time_s += time.perf_counter() - t0
            self.calls += 1

    def _admit(self, payload: bytes, key: str, version: int) -> Verdict:
        try:
            body = self.auth.open(key, payload)
        except WireError as exc:
            raise Rejected("unauthenticated", str(exc)) from None
        try:
            batch = RolloutBatch.decode(body)
        except WireError as exc:
            raise Rejected("garbled", str(exc)) from None
        src = ack_key(*batch.source)
        if batch.seq in self.seen.get(src, ()):  # looked up first (adding no entry): a replay costs no replay
            self.duplicates += 1
            return Verdict("duplicate", source=src)
        admitted = self._check(batch, keys.last_chunk(key))
        self.seen[src].add(batch.seq)  # marked only once every check passed
        lag = version - batch.policy_version
        if lag > self.max_lag or lag < 0:
            self.stale += 1
            return Verdict("stale", admitted, src)
        return Verdict("accepted", admitted, src)

    # ------------------------------------------------------------------ serial: the in-process actor's batch
    def check(self, batch: RolloutBatch) -> Admitted:
        """The same checks for a batch built in this process; Rejected names the failed one."""
        t0 = time.perf_counter()
        try:
            return self._check(batch, None)
        except Rejected as exc:
            self.rejected[exc.reason] += 1
            raise
        finally:
            self.time_s += time.perf_counter() - t0
            self.calls += 1

    def _check(self, batch: RolloutBatch, key_actor: str | None) -> Admitted:
        p, t = self.cfg.problem, self.cfg.train
        inst = batch.inst
        if key_actor is not None and batch.actor != key_actor:
            raise Rejected("wrong_actor", f"batch of actor {batch.actor!r} on the key of {key_actor!r}")
        sizes = range(p.num_customers + 1, max(p.num_customers, p.num_customers_max) + 2)  # nodes, depot included
        if inst.num_nodes not in sizes or inst.split != p.split or inst.batch_size != t.batch_size:
            nodes = f"{sizes[0]}" if len(sizes) == 1 else f"{sizes[0]}..{sizes[-1]}"
            raise Rejected("wrong_problem", f"{inst.batch_size} instances of {inst.num_nodes} nodes, "
                                            f"split={inst.split}; this run trains {t.batch_size} of "
                                            f"{nodes}, split={p.split}")
        self._check_data(batch, key_actor is not None)
        bound = max_steps(inst)
        if batch.actions.shape[1] > bound:
            raise Rejected("too_long", f"routes of {batch.actions.shape[1]} steps; at most {bound} are possible")
        traj = replay(inst, batch.actions)
        bad = int((~traj.valid).sum())
        if bad:
            first = int(torch.nonzero(~traj.valid)[0, 0])
            raise Rejected("infeasible", f"{bad} of {inst.batch_size} routes break the rules or do not finish "
                                         f"(first: instance {first})")
        cost = traj.cost.to(batch.cost.dtype)
        err = (batch.cost - cost).abs()
        tol = COST_RTOL * cost.abs().clamp(min=1.0)
        if bool((err > tol).any()):
            i = int(torch.argmax(err - tol))
            raise Rejected("cost_mismatch", f"claimed cost {float(batch.cost[i]):.6g} for a route of length "
                                            f"{float(cost[i]):.6g} (instance {i})")
        if batch.baseline_cost is not None:
            low, high = cost_bounds(inst, bound)
            bl = batch.baseline_cost
            out = (bl < low * (1 - COST_RTOL) - COST_RTOL) | (bl > high * (1 + COST_RTOL) + COST_RTOL)
            if bool(out.any()):
                i = int(torch.nonzero(out)[0, 0])
                raise Rejected("baseline_range", f"baseline cost {float(bl[i]):.6g} outside "
                                                 f"[{float(low[i]):.6g}, {float(high[i]):.6g}] (instance {i})")
        self._check_likelihood(batch)
        return Admitted(replace(batch, cost=cost), traj)

    def _check_likelihood(self, batch: RolloutBatch) -> None:
        ll = batch.log_likelihood
        low = likelihood_floor(self.cfg, batch.inst, batch.actions.shape[1])
        out = (ll > COST_RTOL) | (ll < low * (1 + COST_RTOL))
        if bool(out.any()):
            i = int(torch.nonzero(out)[0, 0])
            raise Rejected("likelihood_range", f"log-likelihood {float(ll[i]):.6g} outside [{low:.6g}, 0] "
                                               f"(instance {i})")

    def _check_data(self, batch: RolloutBatch, distributed: bool) -> None:
        if batch.data_seed < 0:
            raise Rejected("wrong_data", "no data seed")
        if distributed:
            own = actor_data_seed(self.cfg.train.seed, batch.actor, batch.incarnation, batch.seq)
            if batch.data_seed != own:
                raise Rejected("wrong_data", f"data seed {batch.data_seed} is not the one of {ack_key(*batch.source)} "
                                             f"batch {batch.seq} ({own})")
        got = batch.inst
        want = training_batch(self.cfg, batch.data_seed, got.locs.device)
        same = (torch.equal(got.locs, want.locs.float()) and torch.equal(got.demand, want.demand.float())
                and torch.equal(got.capacity, want.capacity.float()))
        if same and (want.fixed_cost is None) != (got.fixed_cost is None):
            same = False
        if same and want.fixed_cost is not None and got.fixed_cost is not None:
            same = bool(torch.allclose(got.fixed_cost, want.fixed_cost.float(), rtol=1e-6, atol=1e-6))
        if not same:
            raise Rejected("wrong_data", f"the instances are not those of data seed {batch.data_seed}")

    # ------------------------------------------------------------------ counters
    def to_dict(self) -> dict[str, Any]:
        return {"rejected": dict(self.rejected), "duplicates": self.duplicates, "dropped_stale": self.stale,
                "intake_s": self.time_s, "intake_calls": self.calls}

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def restore(self, state: dict[str, Any]) -> None:
        self.rejected.update({str(k): int(v) for k, v in state.get("rejected", {}).items() if k in REASONS})
        self.duplicates = int(state.get("duplicates", 0))
        self.stale = int(state.get("stale", 0))


def cost_bounds(inst: Instances, steps: int) -> tuple[torch.Tensor, torch.Tensor]:
    """[B] bounds on the cost of any feasible route: at least the farthest customer with demand
    there and back; at most `steps` edges, none longer than twice the farthest node's distance from
    the depot; both plus the fixed cost."""
    r = (inst.locs - inst.locs[:, :1]).norm(dim=-1)
    low = 2 * torch.where(inst.demand > 0, r, torch.zeros_like(r)).max(1).values
    high = 2 * r.max(1).values * steps
    return inst.with_fixed(low), inst.with_fixed(high)


def likelihood_floor(cfg: Config, inst: Instances, steps: int) -> float:
    """The least log-likelihood any route of `steps` steps has under any weights: each step's logits
    are clipped to [-tanh_clip, tanh_clip] over at most N nodes, so log p >= -(2 tanh_clip + log N)."""
    return -steps * (2 * cfg.model.tanh_clip + math.log(inst.num_nodes))


def finite_module(module: torch.nn.Module) -> bool:
    """Whether every parameter and buffer of `module` is finite."""
    return all(bool(torch.isfinite(t).all()) for t in module.state_dict().values() if t.is_floating_point())


def finite_tree(obj: Any) -> bool:
    """Whether every floating tensor and float in a nested dict/list (optimizer state) is finite."""
    if isinstance(obj, torch.Tensor):
        return not obj.is_floating_point() or bool(torch.isfinite(obj).all())
    if isinstance(obj, float):
        return math.isfinite(obj)
    if isinstance(obj, dict):
        return all(finite_tree(v) for v in obj.values())
    if isinstance(obj, list | tuple):
        return all(finite_tree(v) for v in obj)
    return True
