"""The learner's one intake: every rollout batch, serial or distributed, enters here.

`Intake.admit(payload, key, version)` (distributed) and `Intake.check(batch)` (serial, the
in-process actor's batch) run the same checks, in this order, and name the first that fails
(the first three, `screen`, run in the Zenoh callback of a distributed learner, before a payload
is queued):

    oversized        more bytes than any batch of this run's problem can take
                     (`RolloutBatch.max_bytes`): dropped before it is even copied
    unauthenticated  the tag is missing or wrong: sealed with the key of the actor whose rollout
                     key it came on (its identity key, derived from the run secret; common/wire/auth.py)
    over_credit      the actor already has its credit of batches waiting (learner/distributed.py:
                     each actor id its own queue, served in turn, so no actor gets more than its
                     share of updates, however many incarnations or batches it sends)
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
    wrong_start      multistart: a route's first customer is not the one the learner derives from
                     the batch's data seed (`training_starts`)
    cost_mismatch    the claimed cost differs from the replayed one
    baseline_mismatch the batch's baseline episodes (routes and costs, at the learner's current
                     baseline version) are not the baseline policy's own: a route breaks the rules,
                     its claimed cost differs from the replayed one, or a step is not the frozen
                     baseline policy's choice, checked in one teacher-forced pass (greedy: a most
                     probable node; sampled, the paper: the inverse-CDF draw of the number that
                     the learner derives from the data seed, `baseline_uniforms`). Claims of an
                     older baseline version are dropped unchecked and the learner rolls out itself
    likelihood_range a claimed log-likelihood no route can have under any weights of this model:
                     above 0, or below steps x (2 x tanh_clip + log N), the least a step's
                     clipped logits allow: a malformed batch. The claim is never used: the
                     distributed source recomputes a lagged batch's log-likelihood under the
                     weights it published as the batch's version (learner/distributed.py
                     `PublishedPolicies`), and a batch of the current version is on-policy
    internal         anything unexpected (logged with its traceback; never raised)

with `duplicate` (a payload seen lately, by its tag, at the screen; or this (actor, incarnation,
seq) handled before: looked up right after decoding, so a replay costs no replay of its routes)
and, for an admitted batch, `stale` (policy version too old or from the future, or, at the
distributed source, a version this learner life has not published). A sequence
number is marked handled only once the batch passed every check, so a rejected forgery cannot
burn a genuine actor's number.
The learner trains on the replayed costs, never on the claimed ones, and on baseline costs it
verified or rolled out itself (`baseline`: the frozen baseline policy, its version and decode
mode, which the intake asks for at each batch); the replay's trajectory is handed on to the
update, which would otherwise replay the routes again (benchmarks/intake_cost.py measures the
intake and the baseline check). No exception leaves `admit`; each rejection is one log line and
a counter by reason (metrics.csv `rejected_batches`, learner_stats.json `rejected`).
"""

from __future__ import annotations

import hashlib
import logging
import math
import threading
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import torch

from common.config import Config
from common.model.policy import AttentionModel, max_steps
from common.vrp.env import Instances, Trajectory, replay
from common.vrp.generate import actor_data_seed, baseline_uniforms, training_batch, training_starts
from common.wire import keys
from common.wire.auth import TAG_BYTES, RunAuth
from common.wire.messages import RolloutBatch, WireError
from common.wire.protocol import ack_key

log = logging.getLogger(__name__)

REASONS = ("oversized", "unauthenticated", "over_credit", "garbled", "wrong_actor", "wrong_problem", "wrong_data",
           "too_long", "infeasible", "wrong_start", "cost_mismatch", "baseline_mismatch", "likelihood_range",
           "internal")
COST_RTOL = 1e-4  # the wire carries costs as float32
RECENT = 4096  # payloads remembered by tag at the screen, so that a burst of replays takes no queue place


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


@dataclass(frozen=True)
class BaselineRef:
    """What the intake checks baseline claims against: the frozen baseline policy, its version
    (the learner's baseline updates) and how its episodes are decoded (greedy or sample)."""

    policy: AttentionModel | None
    version: int
    decode: str


SEEN_WINDOW = 4096  # sequence numbers remembered per source; an older one counts as seen
MAX_SEEN_SOURCES = 65536  # sources remembered at once; the least recently admitted forgotten first


class SeenBatches:
    """Which batches the intake has admitted, by source (actor:incarnation) and sequence number,
    in bounded memory, persisted in the checkpoint so that a resumed learner refuses a replay of a
    batch it trained on before its crash.

    Per source: the newest SEEN_WINDOW sequence numbers, and a floor at or below which every number
    counts as seen (an actor sends 0, 1, 2, ...: a number that far behind is a replay). A source
    whose newest admitted batch was sampled more than `max_lag` versions ago is forgotten: a replay
    of any of its batches is stale by the policy version sealed in it, and the intake refuses it
    as stale after this check. At most MAX_SEEN_SOURCES sources, the least recently admitted
    forgotten first (a flood of incarnations)."""

    def __init__(self) -> None:
        self._sources: dict[str, tuple[int, set[int], int]] = {}  # source -> (floor, seqs, newest policy version)
        self._adds = 0

    def has(self, source: str, seq: int) -> bool:
        entry = self._sources.get(source)
        return entry is not None and (seq <= entry[0] or seq in entry[1])

    def add(self, source: str, seq: int, policy_version: int, version: int, max_lag: int) -> None:
        floor, seqs, newest = self._sources.pop(source, (-1, set(), policy_version))
        seqs.add(seq)
        if len(seqs) > 2 * SEEN_WINDOW:  # amortised: cut back to the window
            kept = sorted(seqs)[-SEEN_WINDOW:]
            floor, seqs = max(floor, kept[0] - 1), set(kept)
        self._sources[source] = (floor, seqs, max(newest, policy_version))  # last: the most recent
        self._adds += 1
        if self._adds % 1024 == 0 or len(self._sources) > MAX_SEEN_SOURCES:
            self.forget(version, max_lag)

    def forget(self, version: int, max_lag: int) -> None:
        """The sources past the policy lag, then the least recent beyond MAX_SEEN_SOURCES."""
        for source in [s for s, (_, _, newest) in self._sources.items() if version - newest > max_lag]:
            del self._sources[source]
        while len(self._sources) > MAX_SEEN_SOURCES:
            del self._sources[next(iter(self._sources))]

    def __len__(self) -> int:
        return len(self._sources)

    def sources(self) -> dict[str, list[int]]:
        """Per source its remembered sequence numbers, sorted (learner_stats.json)."""
        return {s: sorted(seqs) for s, (_, seqs, _) in self._sources.items()}

    def clear(self) -> None:
        self._sources.clear()

    def state_dict(self) -> list[list[Any]]:
        return [[s, floor, newest, sorted(seqs)] for s, (floor, seqs, newest) in self._sources.items()]

    def load_state_dict(self, state: list[list[Any]]) -> None:
        self._sources = {str(s): (int(floor), {int(q) for q in seqs}, int(newest)) for s, floor, newest, seqs in state}


@dataclass
class Intake:
    cfg: Config
    auth: RunAuth = field(default_factory=lambda: RunAuth(None))
    max_lag: int = 4
    rejected: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    duplicates: int = 0
    stale: int = 0
    seen: SeenBatches = field(default_factory=SeenBatches)
    time_s: float = 0.0
    calls: int = 0
    baseline: Callable[[], BaselineRef | None] = lambda: None
    verified_baselines: int = 0
    verify_s: float = 0.0
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)
    _recent: dict[bytes, None] = field(default_factory=dict, repr=False)  # the newest payloads' tags, in order

    @property
    def max_bytes(self) -> int:
        p = self.cfg.problem
        return RolloutBatch.max_bytes(self.cfg.train.batch_size, max(p.num_customers, p.num_customers_max) + 1)

    # ------------------------------------------------------------------ distributed: bytes from the network
    def count(self, reason: str) -> None:
        """One rejection counted (from the Zenoh callback's thread too)."""
        with self._lock:
            self.rejected[reason] += 1

    def refuse(self, key: str, reason: str, detail: str) -> None:
        """One refusal of a payload received on `key`: counted by `reason` and logged as one line
        (every refusal, whether judged here or at the source's queues)."""
        self.count(reason)
        log.warning("rejected a rollout batch on %s: %s: %s", key, reason, detail)

    def count_stale(self) -> None:
        """One admitted batch dropped as stale by the source (no behaviour policy to weigh it by)."""
        with self._lock:
            self.stale += 1

    def screen(self, key: str, payload: Any) -> bytes | None:
        """The cheap checks (size before any copy, then the run tag) of a payload (bytes, or a
        Zenoh ZBytes) received on `key`: its body, or None (counted, one log line). Never raises."""
        return self._judged(key, lambda: self._screen(key, payload), screening=True)

    def admit(self, payload: bytes, key: str, version: int) -> Verdict:
        """Judge one sealed payload received on `key` while the learner is at `version`. Never raises."""
        def judge() -> Verdict:
            body = self._screen(key, payload)
            return Verdict("duplicate") if body is None else self._admit(body, key, version)

        return self._judged(key, judge)

    def admit_body(self, body: bytes, key: str, version: int) -> Verdict:
        """Judge the body of a payload that passed `screen`. Never raises."""
        return self._judged(key, lambda: self._admit(body, key, version))

    def _judged(self, key: str, judge: Callable[[], Any], screening: bool = False) -> Any:
        """judge() with each rejection counted and logged as one line: its Verdict (its body when
        `screening`), or Verdict(reason) (None when `screening`) when it is refused."""
        t0 = time.perf_counter()
        try:
            return judge()
        except Rejected as exc:
            self.refuse(key, exc.reason, exc.detail)
            return None if screening else Verdict(exc.reason)
        except Exception as exc:  # a bug of ours must not stop the learner either
            self.count("internal")
            log.exception("rejected a rollout batch on %s: internal error %s", key, type(exc).__name__)
            return None if screening else Verdict("internal")
        finally:
            if not screening:
                self.time_s += time.perf_counter() - t0
                self.calls += 1

    def _screen(self, key: str, payload: Any) -> bytes | None:
        """The body, or None for a replay of a payload seen lately (counted as a duplicate)."""
        size = len(payload)
        if size > self.max_bytes:
            raise Rejected("oversized", f"{size} bytes; a batch of this run has at most {self.max_bytes}")
        data = payload if isinstance(payload, bytes) else payload.to_bytes()
        try:  # sealed with the key of the actor whose rollout key it came on: no actor speaks for another
            body = self.auth.for_identity(keys.last_chunk(key)).open(key, data)
        except WireError as exc:
            raise Rejected("unauthenticated", str(exc)) from None
        # a replay of a payload seen lately (its tag; without a secret, its digest) goes no further
        mark = data[-TAG_BYTES:] if self.auth.enabled else hashlib.blake2b(data, digest_size=16).digest()
        with self._lock:
            if mark in self._recent:
                self.duplicates += 1
                return None
            self._recent[mark] = None
            if len(self._recent) > RECENT:
                del self._recent[next(iter(self._recent))]
        return body

    def _admit(self, body: bytes, key: str, version: int) -> Verdict:
        try:
            batch = RolloutBatch.decode(body)
        except WireError as exc:
            raise Rejected("garbled", str(exc)) from None
        src = ack_key(*batch.source)
        if self.seen.has(src, batch.seq):  # looked up first (adding no entry): a replay costs no replay
            with self._lock:  # the screen counts duplicates from the Zenoh callback's thread
                self.duplicates += 1
            return Verdict("duplicate", source=src)
        admitted = self._check(batch, keys.last_chunk(key))
        self.seen.add(src, batch.seq, batch.policy_version, version, self.max_lag)  # once every check passed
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
            self.count(exc.reason)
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
        starts = training_starts(self.cfg, batch.data_seed, inst)
        if starts is not None and not torch.equal(batch.actions[:, 0], starts.to(batch.actions.device)):
            wrong = int((batch.actions[:, 0] != starts.to(batch.actions.device)).sum())
            raise Rejected("wrong_start", f"{wrong} of {inst.batch_size} routes do not start at the customer their "
                                          f"data seed gives (multistart)")
        cost = replayed_cost(batch.cost, traj.cost, "cost_mismatch", "cost")
        self._check_likelihood(batch)
        return Admitted(replace(batch, cost=cost, **self._check_baseline(batch, bound)), traj)

    def _check_baseline(self, batch: RolloutBatch, bound: int) -> dict[str, Any]:
        """The batch's baseline claim verified (the fields to keep), or dropped when it is not of
        the current baseline policy (the learner rolls out instead), or Rejected."""
        if batch.baseline_cost is None or batch.baseline_actions is None:
            return {}
        ref = self.baseline()
        if ref is None or ref.policy is None or batch.baseline_version != ref.version:
            return {"baseline_cost": None, "baseline_actions": None, "baseline_version": None}
        t0 = time.perf_counter()
        dev = next(ref.policy.parameters()).device  # the batch is on the CPU, the policy where it trains
        inst, acts = batch.inst.to(dev), batch.baseline_actions.to(dev)
        if acts.shape[1] > bound:
            raise Rejected("baseline_mismatch", f"baseline routes of {acts.shape[1]} steps; at most {bound} are "
                                                "possible")
        traj = replay(inst, acts)
        if not bool(traj.valid.all()):
            raise Rejected("baseline_mismatch", f"{int((~traj.valid).sum())} baseline routes break the rules or do "
                                                "not finish")
        cost = replayed_cost(batch.baseline_cost, traj.cost, "baseline_mismatch", "baseline cost")
        uniforms = None if ref.decode == "greedy" else baseline_uniforms(batch.data_seed, inst)  # as the actor drew
        with torch.no_grad():
            own = ref.policy.own_choices(inst, acts, ref.decode, uniforms, traj)
        if not bool(own.all()):
            first = int(torch.nonzero(~own)[0, 0])
            raise Rejected("baseline_mismatch", f"{int((~own).sum())} baseline routes are not the baseline policy's "
                                                f"{ref.decode} episodes (first: instance {first})")
        self.verified_baselines += 1
        self.verify_s += time.perf_counter() - t0
        return {"baseline_cost": cost}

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
        with self._lock:
            rejected = dict(self.rejected)
        return {"rejected": rejected, "duplicates": self.duplicates, "dropped_stale": self.stale,
                "intake_s": self.time_s, "intake_calls": self.calls, "verified_baselines": self.verified_baselines,
                "baseline_verify_s": self.verify_s}

    @property
    def rejected_total(self) -> int:
        with self._lock:
            return sum(self.rejected.values())

    def restore(self, state: dict[str, Any]) -> None:
        self.rejected.update({str(k): int(v) for k, v in state.get("rejected", {}).items() if k in REASONS})
        self.duplicates = int(state.get("duplicates", 0))
        self.stale = int(state.get("stale", 0))


def replayed_cost(claimed: torch.Tensor, replayed: torch.Tensor, reason: str, what: str) -> torch.Tensor:
    """The replayed costs (as the claim's dtype and device), or Rejected(reason) naming the first
    instance whose claim differs beyond the wire's float32 rounding."""
    cost = replayed.to(claimed.dtype).to(claimed.device)
    err = (claimed - cost).abs()
    tol = COST_RTOL * cost.abs().clamp(min=1.0)
    if bool((err > tol).any()):
        i = int(torch.argmax(err - tol))
        raise Rejected(reason, f"claimed {what} {float(claimed[i]):.6g} for a route of length {float(cost[i]):.6g} "
                               f"(instance {i})")
    return cost


def likelihood_floor(cfg: Config, inst: Instances, steps: int) -> float:
    """The least log-likelihood any route of `steps` steps has under any weights: each step's logits
    are clipped to [-tanh_clip, tanh_clip] over at most N nodes, so log p >= -(2 tanh_clip + log N).
    A model with a distance bias or a local view adds unclipped terms after the clip (learned
    weights times distances, an MLP's scores): no floor then but -inf (only > 0 is refused)."""
    if cfg.model.distance_bias != "none" or cfg.model.local_k > 0:
        return -math.inf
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
