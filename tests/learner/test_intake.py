"""The trust boundary in process: the learner's intake, the actor's weights and acks, the gateway's
jobs and the client's replies, each fed genuine messages with one field changed.

Every hostile input the issue lists gets a named rejection, never an exception, and no accepted
input makes a parameter non-finite. Fuzzing is semantic: hypothesis changes one field of a genuine
message to a value of a plausible type (extreme integers, NaN/inf/huge floats, tensors of the
right or wrong shape), not only random bytes."""

from __future__ import annotations

import copy
import math
from dataclasses import replace
from typing import Any

import msgpack
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from actors.worker import Actor, ActorOptions
from common.model.policy import AttentionModel, max_steps
from common.quantum.remote import GatewayClient, GatewayError, JobOptions, _Replies
from common.vrp import generate
from common.vrp.generate import actor_data_seed, baseline_uniforms
from common.wire import keys
from common.wire.auth import RunAuth
from common.wire.messages import AckMessage, QpuJob, QpuReply, RolloutBatch, WeightsMessage, WireError, pack_tensor
from learner.core import AdmittedBatch, LearnerCore
from learner.intake import BaselineRef, Intake, likelihood_floor
from qpu_gateway.admission import Admission, job_work
from qpu_gateway.backends import make_backend
from qpu_gateway.core import Gateway, GatewayOptions
from qpu_gateway.jobs import circuit_count
from qpu_gateway.service import GatewayServer, _claimed_client
from qpu_gateway.topology import load_chip
from tests.helpers import small_config

RUN = "trust"
KEY = keys.rollouts(RUN, "a0")
AUTH = RunAuth(bytes(range(32)))  # the run secret: the learner's and the gateway's
A0 = AUTH.for_identity("a0")  # actor a0's own key: its rollouts, its gateway jobs and their replies


def _cfg(preset: str = "kool-cvrp20"):
    return small_config(preset, baseline="ttest", warmup_epochs=0)


CFG = _cfg()
POLICY = AttentionModel(CFG)
BASELINE = copy.deepcopy(POLICY).eval()  # frozen: never in train mode (which moves norm statistics)


def genuine(seq: int = 0, cfg=CFG, policy: AttentionModel = POLICY, version: int = 0,
            seed: int | None = None) -> RolloutBatch:
    """Actor a0's (incarnation 11) batch `seq`, sampled honestly from data seed `seed` (default: the
    one the learner derives for it)."""
    seed = actor_data_seed(cfg.train.seed, "a0", 11, seq) if seed is None else seed
    inst = generate(cfg.problem, cfg.train.batch_size, seed)
    with torch.no_grad():
        roll = policy.train().decode(inst, "sample", torch.Generator().manual_seed(seq))
        bl = BASELINE.decode(inst, "greedy")
    return RolloutBatch("a0", 11, seq, version, 0, inst, roll.actions, roll.cost, roll.log_likelihood, bl.cost, seed,
                        bl.actions)


def admit(intake: Intake, batch: RolloutBatch | bytes, key: str = KEY, version: int = 0, seal: bool = True) -> str:
    body = batch if isinstance(batch, bytes) else batch.encode()
    return intake.admit(AUTH.for_identity(keys.last_chunk(key)).seal(key, body) if seal else body, key,
                        version).outcome


def with_field(batch: RolloutBatch, name: str, value: Any) -> bytes:
    obj = msgpack.unpackb(batch.encode(), raw=False)
    obj[name] = value
    return msgpack.packb(obj, use_bin_type=True)


def baseline_ref() -> BaselineRef:
    """The learner's baseline as the intake sees it: BASELINE at baseline version 0, greedy."""
    return BaselineRef(BASELINE, 0, "greedy")


@pytest.fixture
def intake() -> Intake:
    return Intake(CFG, AUTH, max_lag=4, baseline=baseline_ref)


def test_a_genuine_batch_is_accepted_with_the_replayed_cost(intake: Intake) -> None:
    b = genuine(0)
    v = intake.admit(A0.seal(KEY, b.encode()), KEY, 0)
    assert v.outcome == "accepted" and v.admitted is not None
    assert torch.allclose(v.admitted.batch.cost, b.cost, rtol=1e-6)
    assert bool(v.admitted.traj.valid.all())
    assert admit(intake, b) == "duplicate"
    assert intake.rejected_total == 0 and intake.duplicates == 1


def _demand_with(b: RolloutBatch, node: int, value: float, dtype: torch.dtype) -> bytes:
    d = b.inst.demand.clone()
    d[0, node] = value
    return with_field(b, "demand", pack_tensor(d.to(dtype)))


def _padded(b: RolloutBatch) -> RolloutBatch:
    pad = torch.zeros(b.inst.batch_size, max_steps(b.inst) + 1 - b.actions.shape[1], dtype=b.actions.dtype)
    return replace(b, actions=torch.cat([b.actions, pad], 1))


def _other_problem(b: RolloutBatch) -> RolloutBatch:
    cfg = _cfg("paper")
    return genuine(1, cfg, AttentionModel(cfg))


def _full(b: RolloutBatch, v: float) -> torch.Tensor:
    return torch.full((b.inst.batch_size,), v)


def _one_baseline_route_swapped(b: RolloutBatch) -> RolloutBatch:
    """Instance 3's baseline route replaced by its sampled route (a real route, its real cost)."""
    t = max(b.actions.shape[1], b.baseline_actions.shape[1])
    acts = torch.nn.functional.pad(b.baseline_actions, (0, t - b.baseline_actions.shape[1]))
    acts[3] = torch.nn.functional.pad(b.actions[3], (0, t - b.actions.shape[1]))
    cost = b.baseline_cost.clone()
    cost[3] = b.cost[3]
    assert not torch.equal(acts[3, :b.baseline_actions.shape[1]], b.baseline_actions[3])
    return replace(b, baseline_actions=acts, baseline_cost=cost)


# case: (expected reason, payload from the genuine batch b, key, seal with the run secret)
HOSTILE: dict[str, tuple[str, Any, str, bool]] = {
    "data_seed_string": ("garbled", lambda b: with_field(b, "data_seed", "x"), KEY, True),
    "actions_empty": ("garbled", lambda b: with_field(b, "actions", pack_tensor(
        torch.zeros(b.inst.batch_size, 0, dtype=torch.int16))), KEY, True),
    "demand_inf": ("garbled", lambda b: _demand_with(b, 3, math.inf, torch.float32), KEY, True),
    "baseline_nan": ("garbled", lambda b: with_field(b, "baseline_cost", pack_tensor(_full(b, math.nan))), KEY, True),
    "actor_newline": ("garbled", lambda b: with_field(b, "actor", "a0\n"), KEY, True),
    "seq_2_63": ("garbled", lambda b: with_field(b, "seq", 1 << 63), KEY, True),
    "demand_above_capacity": ("wrong_data", lambda b: _demand_with(b, 2, float(b.inst.capacity[0]) + 5,
                                                                   torch.int32), KEY, True),
    "other_data": ("wrong_data", lambda b: replace(b, data_seed=b.data_seed + 1), KEY, True),
    "no_seed": ("wrong_data", lambda b: replace(b, data_seed=-1), KEY, True),
    # an insider's data, each batch otherwise genuine: a seed of its choice, another batch's seed
    "chosen_seed": ("wrong_data", lambda b: genuine(b.seq, seed=12345), KEY, True),
    "replayed_seed": ("wrong_data", lambda b: genuine(b.seq, seed=actor_data_seed(CFG.train.seed, "a0", 11, 0)),
                      KEY, True),
    "other_actors_seed": ("wrong_data", lambda b: genuine(b.seq, seed=actor_data_seed(CFG.train.seed, "a1", 11,
                                                                                      b.seq)), KEY, True),
    "cost_3e38": ("cost_mismatch", lambda b: replace(b, cost=_full(b, 3e38)), KEY, True),
    "cost_minus_1000": ("cost_mismatch", lambda b: replace(b, cost=_full(b, -1000.0)), KEY, True),
    "baseline_3e38": ("baseline_mismatch", lambda b: replace(b, baseline_cost=_full(b, 3e38)), KEY, True),
    "baseline_minus_3e38": ("baseline_mismatch", lambda b: replace(b, baseline_cost=_full(b, -3e38)), KEY, True),
    "baseline_zero": ("baseline_mismatch", lambda b: replace(b, baseline_cost=_full(b, 0.0)), KEY, True),
    # an insider's baselines: twice the true cost of the true routes; or real, feasible routes with
    # their true costs that are not the baseline policy's (its own sampled ones; one route changed)
    "baseline_twice": ("baseline_mismatch", lambda b: replace(b, baseline_cost=2 * b.baseline_cost), KEY, True),
    "baseline_not_greedy": ("baseline_mismatch", lambda b: replace(b, baseline_cost=b.cost,
                                                                   baseline_actions=b.actions), KEY, True),
    "baseline_one_route_swapped": ("baseline_mismatch", lambda b: _one_baseline_route_swapped(b), KEY, True),
    "baseline_infeasible": ("baseline_mismatch", lambda b: replace(b, baseline_actions=torch.zeros_like(
        b.baseline_actions)), KEY, True),
    "baseline_without_routes": ("garbled", lambda b: with_field(b, "baseline_actions", None), KEY, True),
    "likelihood_minus_1e9": ("likelihood_range", lambda b: replace(b, log_likelihood=_full(b, -1e9)), KEY, True),
    "random_routes": ("infeasible", lambda b: replace(b, actions=torch.randint(
        0, b.inst.num_nodes, b.actions.shape, generator=torch.Generator().manual_seed(0)), cost=_full(b, -1000.0)),
        KEY, True),
    "all_depot": ("infeasible", lambda b: replace(b, actions=torch.zeros_like(b.actions), cost=_full(b, 0.0)),
                  KEY, True),
    "too_long": ("too_long", _padded, KEY, True),
    "other_actor_key": ("wrong_actor", lambda b: b, keys.rollouts(RUN, "a1"), True),
    "wrong_size": ("wrong_problem", _other_problem, KEY, True),
    "unsealed": ("unauthenticated", lambda b: b, KEY, False),
    # an insider holding its own identity key (a1's) seals a batch for a0's key: it cannot speak as a0
    "sealed_by_another_actor": ("unauthenticated", lambda b: AUTH.for_identity("a1").seal(KEY, b.encode()), KEY,
                                False),
    "sealed_for_other_key": ("unauthenticated", lambda b: A0.seal(keys.rollouts(RUN, "a1"), b.encode()), KEY,
                             False),
}


@pytest.mark.parametrize("case", sorted(HOSTILE))
def test_each_hostile_batch_is_rejected_by_name(intake: Intake, case: str) -> None:
    b = genuine(1)
    reason, make, key, seal = HOSTILE[case]
    assert admit(intake, make(b), key, seal=seal) == reason
    assert intake.rejected == {reason: 1}
    assert not intake.seen.has(f"a0:{b.incarnation}", b.seq)  # a rejected batch burns no sequence number
    assert admit(intake, b) == "accepted"  # the genuine batch with the same number is still taken


def test_staleness_and_future_versions(intake: Intake) -> None:
    assert admit(intake, replace(genuine(2), policy_version=10), version=15) == "stale"
    assert admit(intake, replace(genuine(3), policy_version=16), version=15) == "stale"  # from the future
    assert admit(intake, replace(genuine(4), policy_version=13), version=15) == "accepted"
    assert intake.stale == 2


def test_genuine_log_likelihoods_lie_above_the_floor() -> None:
    """The likelihood range is never tighter than real routes."""
    for seq in range(4):
        b = genuine(seq)
        ll_low = likelihood_floor(CFG, b.inst, b.actions.shape[1])
        assert bool((b.log_likelihood <= 0).all()) and bool((b.log_likelihood >= ll_low).all())


def test_baseline_claims_are_verified_or_dropped(intake: Intake) -> None:
    """A claim at the current baseline version is checked and kept (the replayed cost); one of
    another version, or while the baseline uses no rollout, is dropped for the learner to roll out."""
    b = genuine(6)
    v = intake.admit(A0.seal(KEY, b.encode()), KEY, 0)
    assert v.outcome == "accepted" and v.admitted is not None and intake.verified_baselines == 1
    assert torch.allclose(v.admitted.batch.baseline_cost, b.baseline_cost, rtol=1e-6)
    old = replace(genuine(7), baseline_version=3, baseline_cost=3 * genuine(7).baseline_cost)
    v = intake.admit(A0.seal(KEY, old.encode()), KEY, 0)
    assert v.outcome == "accepted" and v.admitted is not None
    assert v.admitted.batch.baseline_cost is None and v.admitted.batch.baseline_version is None
    none = Intake(CFG, AUTH, max_lag=4)  # no rollout baseline: nothing to check against
    v = none.admit(A0.seal(KEY, replace(b, baseline_cost=2 * b.baseline_cost).encode()), KEY, 0)
    assert v.outcome == "accepted" and v.admitted is not None and v.admitted.batch.baseline_cost is None
    assert intake.verified_baselines == 1


def test_sampled_baseline_episodes_are_checked_against_the_learners_numbers() -> None:
    """The paper's sampled baseline: episodes drawn from the data seed's numbers pass, the same
    policy's episodes drawn from other numbers (an actor picking its luckiest draws) do not."""
    cfg = small_config("paper")
    assert cfg.train.baseline_decode == "sample"
    torch.manual_seed(1)
    policy = AttentionModel(cfg).eval()
    intake = Intake(cfg, AUTH, max_lag=4, baseline=lambda: BaselineRef(policy, 0, "sample"))
    seed = actor_data_seed(cfg.train.seed, "a0", 11, 0)
    inst = generate(cfg.problem, cfg.train.batch_size, seed)
    with torch.no_grad():
        roll = policy.decode(inst, "sample", torch.Generator().manual_seed(0))
        u = baseline_uniforms(seed, inst)
        own = policy.decode(inst, "sample", uniforms=u)
        other = policy.decode(inst, "sample", uniforms=torch.rand(u.shape, generator=torch.Generator().manual_seed(9)))

    def batch(bl) -> RolloutBatch:
        return RolloutBatch("a0", 11, 0, 0, 0, inst, roll.actions, roll.cost, roll.log_likelihood, bl.cost, seed,
                            bl.actions)

    assert admit(intake, batch(other)) == "baseline_mismatch"
    assert admit(intake, batch(own)) == "accepted" and intake.verified_baselines == 1


# --------------------------------------------------------------------------- fuzzing: rollouts
_LEARNER: list[tuple[LearnerCore, Intake]] = []


def _learner() -> tuple[LearnerCore, Intake]:
    """The learner's core and intake, as the distributed learner has them (built once)."""
    if not _LEARNER:
        core = LearnerCore(CFG)
        core.begin_epoch()
        frozen = core.baseline.frozen_policy()
        assert frozen is not None
        frozen.load_state_dict(BASELINE.state_dict())  # the genuine batches' baseline policy
        _LEARNER.append((core, Intake(CFG, AUTH, max_lag=CFG.train.max_policy_lag, baseline=core.baseline_ref)))
    return _LEARNER[0]


_GENUINE = genuine(5)
_FIELDS = ["actor", "incarnation", "seq", "policy_version", "baseline_version", "data_seed", "split", "locs",
           "demand", "capacity", "actions", "cost", "log_likelihood", "baseline_cost", "baseline_actions", "fixed_cost",
           "schema", "type"]
_FLOATS = st.sampled_from([math.nan, math.inf, -math.inf, 3e38, -3e38, 1e-45, 0.0, -1.0, 1e6])
_INTS = st.sampled_from([-1, 0, 1, 2, (1 << 63) - 1, 1 << 63, (1 << 64) - 1, -(1 << 63)])


@st.composite
def mutated_rollout(draw) -> bytes:
    obj = msgpack.unpackb(_GENUINE.encode(), raw=False)
    name = draw(st.sampled_from(_FIELDS))
    old = obj.get(name)
    if isinstance(old, dict):  # a tensor: perturb values, or change dtype/shape
        t = {"dtype": old["dtype"], "shape": list(old["shape"]), "data": old["data"]}
        arr = np.frombuffer(old["data"], dtype={"f32": "<f4", "i16": "<i2", "i32": "<i4"}[old["dtype"]]).copy()
        how = draw(st.sampled_from(["value", "shape", "dtype", "drop"]))
        if how == "value" and arr.size:
            idx = draw(st.integers(0, arr.size - 1))
            if arr.dtype.kind == "f":
                arr[idx] = draw(_FLOATS)
            else:
                arr[idx] = draw(st.sampled_from([-1, 0, 1, 21, 22, 30, 31, 100, np.iinfo(arr.dtype).max]))
            t["data"] = arr.tobytes()
        elif how == "shape":
            t["shape"] = draw(st.sampled_from([[1], [0], list(reversed(t["shape"])), t["shape"] + [1], [1 << 30]]))
        elif how == "dtype":
            t["dtype"] = draw(st.sampled_from(["f32", "f64", "i64", "u8", "c64"]))
        else:
            t = None
        obj[name] = t
    else:
        obj[name] = draw(st.one_of(_INTS, _FLOATS, st.booleans(), st.none(), st.text(max_size=5),
                                   st.sampled_from(["a0", "a1", ".x", "a/b", "a0\n"])))
    return msgpack.packb(obj, use_bin_type=True)


@settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck))
@given(mutated_rollout())
def test_fuzzed_rollouts_never_raise_and_never_spoil_the_weights(payload: bytes) -> None:
    core, intake = _learner()
    v = intake.admit(A0.seal(KEY, payload), KEY, core.version)
    if v.outcome == "accepted":
        assert v.admitted is not None
        core.update(AdmittedBatch(v.admitted, 0.0))
        intake.seen.clear()  # let the next example reuse the sequence number
    assert core.state_finite()


# --------------------------------------------------------------------------- fuzzing: weights and acks
class _Payload:
    def __init__(self, data: bytes) -> None:
        self._d = data

    def to_bytes(self) -> bytes:
        return self._d

    def __len__(self) -> int:
        return len(self._d)


class _Sample:
    def __init__(self, key: str, data: bytes) -> None:
        self.key_expr, self.payload = key, _Payload(data)


def _actor() -> Actor:
    a = Actor(None, ActorOptions(RUN, "a0", 11), CFG, auth=AUTH)  # type: ignore[arg-type]
    msg = WeightsMessage("policy", 1, CFG.model_hash(), 0, POLICY.state_dict(), True, CFG.to_dict())
    assert a._offer(AUTH.seal(keys.weights(RUN), msg.encode()), keys.weights(RUN))
    assert a.core.apply_pending() and a.core.version == 1
    return a


_ACTOR = _actor()
_GOOD = {k: v.clone() for k, v in POLICY.state_dict().items()}


@st.composite
def mutated_weights(draw) -> tuple[str, bytes]:
    state = {k: v.clone() for k, v in _GOOD.items()}
    version = draw(st.sampled_from([0, 1, 2, 5, (1 << 63) - 1]))
    config_hash = CFG.model_hash()
    how = draw(st.sampled_from(["nan", "shape", "missing", "extra", "hash", "dtype", "none", "key", "kind"]))
    name = draw(st.sampled_from(sorted(state)))
    kind, key = "policy", keys.weights(RUN)
    if how == "nan" and state[name].is_floating_point() and state[name].numel():
        state[name].view(-1)[0] = draw(st.sampled_from([math.nan, math.inf, -math.inf]))
    elif how == "shape":
        state[name] = torch.zeros(3, 1)
    elif how == "missing":
        del state[name]
    elif how == "extra":
        state["intruder"] = torch.zeros(2)
    elif how == "hash":
        config_hash = "0" * 16
    elif how == "dtype" and state[name].is_floating_point():
        state[name] = state[name].double()
    elif how == "key":
        key = keys.acks(RUN)
    elif how == "kind":
        kind = "baseline"
    body = WeightsMessage(kind, version, config_hash, 0, state, True, CFG.to_dict()).encode()
    return key, AUTH.seal(key, body) if draw(st.booleans()) else body


@settings(max_examples=80, deadline=None, suppress_health_check=list(HealthCheck))
@given(mutated_weights(), st.binary(max_size=40))
def test_fuzzed_weights_and_acks_never_reach_the_actors_model(item: tuple[str, bytes], junk: bytes) -> None:
    key, payload = item
    a = _ACTOR
    before = a.core.version
    a._on_weights(_Sample(key, payload))
    a.core.apply_pending()
    params = a.core.policy.state_dict()
    assert all(bool(torch.isfinite(v).all()) for v in params.values() if v.is_floating_point())
    genuine_now = all(torch.equal(params[k], _GOOD[k]) for k in _GOOD)
    assert genuine_now  # every mutation changes the tensors' meaning, so none may be loaded ...
    assert a.core.version >= before  # ... and versions only grow
    a.core.versions["policy"] = 1
    for ack in (junk, AckMessage(3, {"a0:11": 2}).encode(), AUTH.seal(keys.acks(RUN), junk)):
        a._on_acks(_Sample(keys.acks(RUN), ack))  # never raises
    assert a.unacked.acked == -1  # an unsealed acknowledgement counts for nothing


def test_genuine_weights_load_and_a_sealed_acknowledgement_counts() -> None:
    a = _actor()
    other = AttentionModel(CFG)
    msg = WeightsMessage("policy", 2, CFG.model_hash(), 0, other.state_dict(), True, CFG.to_dict())
    a._on_weights(_Sample(keys.weights(RUN), AUTH.seal(keys.weights(RUN), msg.encode())))
    assert a.core.apply_pending() and a.core.version == 2
    assert all(torch.equal(a.core.policy.state_dict()[k], v) for k, v in other.state_dict().items())
    a._on_acks(_Sample(keys.acks(RUN), AUTH.seal(keys.acks(RUN), AckMessage(2, {"a0:11": 4}).encode())))
    assert a.unacked.acked == 4 and a.core.acked_version == 2
    assert a.core.rejected == {}


def test_with_a_learner_key_only_the_learners_signed_weights_and_acks_count_and_old_lives_are_refused() -> None:
    """An insider holding the run secret (an actor, the gateway) seals weights at version 2^63-1 and
    acks: refused, the actor keeps its weights. The learner's signed weights load; a learner
    restarted from an earlier checkpoint (a newer life, a lower version) is believed; the first
    life's messages replayed after it are refused, weights and acks alike."""
    from common.wire.signing import LearnerSigner, LearnerVerifier, strip_signature

    first = LearnerSigner.new()
    pub = LearnerVerifier(first.public_hex, "test")
    a = Actor(None, ActorOptions(RUN, "a0", 11), CFG, auth=AUTH, learner_key=pub)  # type: ignore[arg-type]
    wkey, akey = keys.weights(RUN), keys.acks(RUN)

    def weights(version: int, model: AttentionModel) -> bytes:
        return WeightsMessage("policy", version, CFG.model_hash(), 0, model.state_dict(), True, CFG.to_dict()).encode()

    def signed(signer: LearnerSigner, key: str, body: bytes) -> bytes:
        return AUTH.seal(key, signer.sign(key, body))

    a._on_weights(_Sample(wkey, signed(first, wkey, weights(5, POLICY))))
    assert a.core.apply_pending() and a.core.version == 5
    a._on_acks(_Sample(akey, signed(first, akey, AckMessage(5, {"a0:11": 1}).encode())))
    assert (a.unacked.acked, a.core.acked_version) == (1, 5)
    forged = AttentionModel(CFG)
    a._on_weights(_Sample(wkey, AUTH.seal(wkey, weights((1 << 63) - 1, forged))))  # the run tag alone
    impostor = LearnerSigner.new()  # another key pair: a valid signature, not the learner's
    a._on_weights(_Sample(wkey, signed(impostor, wkey, weights((1 << 63) - 1, forged))))
    moved = signed(first, akey, weights(9, forged))  # the learner's signature for another key
    a._on_weights(_Sample(wkey, moved))
    a._on_acks(_Sample(akey, AUTH.seal(akey, AckMessage(7, {"a0:11": 99}).encode())))
    assert not a.core.apply_pending() and a.core.version == 5 and a.unacked.acked == 1
    assert a.core.rejected == {"weights": 3, "acks": 1}
    assert strip_signature(AUTH.unverified_body(signed(first, wkey, b"body"))) == b"body"
    # the learner is restarted from version 3's checkpoint: a new life, same key pair (a new launch
    # would hand out a new pair); its version 3 is taken, the old life's version 6 is not
    old_life_6 = signed(first, wkey, weights(6, forged))
    old_ack = signed(first, akey, AckMessage(6, {"a0:11": 50}).encode())
    second = LearnerSigner(first.private_hex, "test", life=first.life + 1)
    a._on_weights(_Sample(wkey, signed(second, wkey, weights(3, POLICY))))
    assert a.core.apply_pending() and a.core.version == 3
    a._on_acks(_Sample(akey, signed(second, akey, AckMessage(3, {"a0:11": 2}).encode())))
    a._on_weights(_Sample(wkey, old_life_6))
    a._on_acks(_Sample(akey, old_ack))
    assert not a.core.apply_pending() and a.core.version == 3 and a.unacked.acked == 2
    assert a.core.acked_version == 3  # the new life's, not the highest of all lives (which would hold batches back)
    assert a.core.rejected == {"weights": 4, "acks": 2}


# --------------------------------------------------------------------------- fuzzing: gateway jobs and replies
class _Query:
    def __init__(self, key: str, data: bytes) -> None:
        self.key_expr, self.payload = key, _Payload(data)
        self.replies: list[bytes] = []

    def reply(self, key: str, payload: bytes) -> None:
        self.replies.append(payload)

    def drop(self) -> None:
        pass


JOBS = keys.qpu_jobs(RUN)


def _job(heads: int = 2, n: int = 5, shots: int = 0, client: str = "a0", job_id: str = "j") -> QpuJob:
    g = torch.Generator().manual_seed(heads * 100 + n)
    ang = torch.rand(heads, n, 3, generator=g, dtype=torch.float64) * 6
    return QpuJob(job_id, "line6", "QK", shots, 60_000.0, ang, ang.flip(1), client)


@st.composite
def mutated_job(draw) -> bytes:
    obj = msgpack.unpackb(_job().encode(), raw=False)
    name = draw(st.sampled_from(sorted(obj)))
    if isinstance(obj[name], dict):
        obj[name] = draw(st.sampled_from([
            pack_tensor(torch.full((2, 5, 3), math.nan, dtype=torch.float64)),
            pack_tensor(torch.zeros(65, 5, 3, dtype=torch.float64)), pack_tensor(torch.zeros(2, 65, 3)),
            pack_tensor(torch.zeros(2, 5, 4)), pack_tensor(torch.zeros(2, 5, 3, dtype=torch.int64)), None]))
    else:
        obj[name] = draw(st.one_of(_INTS, _FLOATS, st.booleans(), st.none(), st.text(max_size=4),
                                   st.sampled_from(["4q", "line6", "factorized", "QK", "XX", "a/b", ""])))
    return msgpack.packb(obj, use_bin_type=True)


_GW = Gateway(load_chip("aspen-8"), make_backend("exact", None, 0))
_SERVER = GatewayServer(_GW, AUTH)


@settings(max_examples=100, deadline=None, suppress_health_check=list(HealthCheck))
@given(mutated_job(), st.booleans())
def test_fuzzed_jobs_get_one_reply_each_and_the_gateway_goes_on(body: bytes, sealed: bool) -> None:
    q = _Query(JOBS, A0.seal(JOBS, body) if sealed else body)
    _SERVER.on_query(q)  # never raises
    _GW.process_pending()
    assert len(q.replies) == 1
    rep = QpuReply.decode(AUTH.for_identity(_claimed_client(q.payload.to_bytes())).open(JOBS, q.replies[0]))
    assert rep.ok == (rep.values is not None)
    if not sealed:
        assert not rep.ok and rep.error.startswith("unauthenticated")
    assert _GW.admission.pending_work == 0 and not _GW.admission.client_work  # every job's budget share was given back


def test_the_largest_legal_job_is_refused_within_its_budget() -> None:
    """64 heads x 64 nodes x 10^6 shots: 5e11 circuit-shots, answered 'over budget' before any
    circuit is built; a job within budget from the same client is still served."""
    gw = Gateway(load_chip("aspen-8"), make_backend("sampled", None, 0))
    srv = GatewayServer(gw, AUTH)
    big = _job(64, 64, 1_000_000, job_id="big")
    q = _Query(JOBS, A0.seal(JOBS, big.encode()))
    srv.on_query(q)
    rep = QpuReply.decode(A0.open(JOBS, q.replies[0]))
    assert not rep.ok and rep.error.startswith("over budget") and gw.queued == 0
    assert gw.counters.over_budget == 1 and gw.counters.circuits == 0
    small = gw.submit(_job(1, 3, 100, job_id="small"))
    gw.process_pending()
    assert small.reply is not None and small.reply.ok


def test_one_client_cannot_take_the_whole_gateway() -> None:
    job = _job(2, 5, 0, client="greedy")  # 2 x 25 x 2 settings = 100 circuits, no shots
    work = job_work(100, 0)
    gw = Gateway(load_chip("aspen-8"), make_backend("exact", None, 0), GatewayOptions(
        max_job_work=100 * work, max_pending_work=200 * work, client_share=0.5))
    first = [gw.submit(replace(job, job_id=f"g{i}")) for i in range(100)]
    assert all(p.reply is None for p in first)
    over = gw.submit(replace(job, job_id="g-over"))
    assert over.reply is not None and over.reply.error.startswith("busy: client greedy")
    other = gw.submit(_job(2, 5, 0, client="polite", job_id="p0"))
    assert other.reply is None  # another client still gets in
    gw.process_pending()
    assert gw.admission.pending_work == 0 and all(p.reply is not None and p.reply.ok for p in [*first, other])


def test_work_is_priced_per_circuit_and_per_shot_and_replays_are_refused() -> None:
    """shots = 1 is not nearly free: a job of many one-shot circuits is over budget as one of few
    circuits with many shots is; a job asked again (a captured payload) gets a replay error and
    costs its client's share nothing."""
    budget = job_work(1000, 500)
    gw = Gateway(load_chip("aspen-8"), make_backend("sampled", None, 0), GatewayOptions(max_job_work=budget))
    many = _job(8, 12, 1, job_id="many")  # 8 heads x 144 pairs x 2 settings: 2,304 circuits of one shot
    assert circuit_count(many) == 2304 and job_work(2304, 1) > budget
    p = gw.submit(many)
    assert p.reply is not None and p.reply.error.startswith("over budget") and gw.counters.over_budget == 1
    ok = _job(1, 3, 100, job_id="once", client="c")
    q = _Query(JOBS, AUTH.for_identity("c").seal(JOBS, ok.encode()))
    srv = GatewayServer(gw, AUTH)
    srv.on_query(q)
    again = _Query(JOBS, AUTH.for_identity("c").seal(JOBS, ok.encode()))  # the same sealed job, replayed
    srv.on_query(again)
    rep = QpuReply.decode(AUTH.for_identity("c").open(JOBS, again.replies[0]))
    assert not rep.ok and rep.error.startswith("replay: job once of client c") and gw.counters.replays == 1
    assert gw.admission.client_work == {"c": job_work(circuit_count(ok), 100)}  # only the first holds a share
    gw.process_pending()
    assert QpuReply.decode(AUTH.for_identity("c").open(JOBS, q.replies[0])).ok and gw.admission.pending_work == 0


def test_no_replay_outlives_the_gateways_memory(monkeypatch: pytest.MonkeyPatch) -> None:
    """A job states when it was sent, under its seal: one older than its deadline plus the clock
    skew (or from the future) is refused as stale, so a job id need only be remembered for that
    span; forgotten after it, a replay of the job is still refused (stale), however many jobs came
    between; a client holding REMEMBERED_PER_CLIENT ids in their span is refused as busy."""
    import qpu_gateway.admission as admission

    gw = Gateway(load_chip("aspen-8"), make_backend("sampled", None, 0))
    adm = Admission()

    def refusal(j: QpuJob, t: float) -> str | None:  # the replay check comes first in admission
        return adm.admit(j, 1, t)[1]

    now = 1_000_000.0
    job = replace(_job(1, 3, 100, job_id="old", client="c"), deadline_ms=10_000.0, sent_at=now)
    assert refusal(job, now + 1) is None
    assert refusal(job, now + 2).startswith("replay: job old")  # type: ignore[union-attr]
    span = 10.0 + admission.CLOCK_SKEW_S
    later = replace(job, job_id="new", sent_at=now + span + 1)
    assert refusal(later, now + span + 1) is None  # forgets "old": no replay of it can pass now
    assert adm.remembered("c") == 1  # "new" only
    assert refusal(job, now + span + 1).startswith("stale: job old of client c")  # type: ignore[union-attr]
    ahead = replace(job, job_id="ahead", sent_at=now + span + 1 + admission.CLOCK_SKEW_S + 5)
    assert refusal(ahead, now + span + 1).startswith("stale")  # type: ignore[union-attr]
    monkeypatch.setattr(admission, "REMEMBERED_PER_CLIENT", 3)
    t = now + span + 2
    got = [refusal(replace(job, job_id=f"f{i}", sent_at=t), t) for i in range(3)]
    assert got[:2] == [None, None] and got[2].startswith("busy: client c has 3 jobs")  # type: ignore[union-attr]
    sealed = _Query(JOBS, AUTH.for_identity("c").seal(JOBS, replace(job, job_id="w", sent_at=1.0).encode()))
    GatewayServer(gw, AUTH).on_query(sealed)  # the real intake: a job captured long ago
    rep = QpuReply.decode(AUTH.for_identity("c").open(JOBS, sealed.replies[0]))
    assert not rep.ok and rep.error.startswith("stale: job w") and gw.admission.pending_work == 0


def test_the_gateways_replay_memory_is_bounded_in_clients_and_in_all(monkeypatch: pytest.MonkeyPatch) -> None:
    """Thousands of clients and jobs: at most MAX_CLIENTS clients and MAX_REMEMBERED job ids in
    their replay span; beyond, "busy" (nothing remembered); once their spans pass, all forgotten
    and new jobs admitted."""
    import qpu_gateway.admission as admission

    now, deadline = 1_000_000.0, 10_000.0
    span = deadline / 1000 + admission.CLOCK_SKEW_S
    base = replace(_job(1, 3, 100), deadline_ms=deadline, sent_at=now)
    adm = Admission(max_job_work=10**12, max_pending_work=10**15, client_share=1.0)

    def refusal(client: str, job_id: str, t: float) -> str | None:
        return adm._replay_refusal(replace(base, client=client, job_id=job_id, sent_at=t), t)

    got = [refusal(f"c{i}", "j", now) for i in range(admission.MAX_CLIENTS + 500)]  # the real bound: 4,096
    assert got.count(None) == admission.MAX_CLIENTS and all(r.startswith("busy: 4096 clients") for r in got[-500:])
    assert refusal("c0", "j2", now + 1) is None  # a client already remembered is not refused for the count
    later = now + span + 2  # every span passed: every client forgotten at the next one's arrival
    assert refusal("new", "j", later) is None and len(adm._asked) == 1 and adm._remembered == 1
    monkeypatch.setattr(admission, "MAX_REMEMBERED", 5000)
    got = [refusal(f"d{i}", f"j{k}", later) for i in range(3000) for k in range(2)]  # 6,000 ids asked
    assert got.count(None) == 4999 and adm._remembered == 5000  # with "new"'s
    assert got[-1].startswith("busy: the gateway remembers 5000 jobs")  # type: ignore[union-attr]
    assert sum(adm.remembered(f"d{i}") for i in range(3000)) == 4999
    assert refusal("late", "j", later + span + 2) is None and adm._remembered == 1


def test_a_simulated_batch_runs_in_chunks_with_deadlines_between(monkeypatch: pytest.MonkeyPatch) -> None:
    """A simulating backend runs a batch in chunks of CHUNK_CIRCUITS: a job whose deadline passes
    during the first chunk is answered 'timeout' and none of its circuits are in a later chunk."""
    import qpu_gateway.execution as execution

    monkeypatch.setattr(execution, "CHUNK_CIRCUITS", 64)
    gw = Gateway(load_chip("aspen-8"), make_backend("sampled", None, 0))
    chunks: list[set[int]] = []
    run = gw.backend.run_tasks

    def spy(tasks, *args, **kw):
        chunks.append({t.job for t in tasks})
        if len(chunks) == 1:
            late.job = replace(late.job, deadline_ms=1e-3)  # passes while the first chunk runs
        return run(tasks, *args, **kw)

    gw.backend.run_tasks = spy  # type: ignore[method-assign]
    late = gw.submit(_job(4, 6, 50, job_id="late"))
    fine = gw.submit(_job(4, 6, 50, job_id="fine"))
    gw.process_pending()
    assert len(chunks) > 2 and 0 in chunks[0]
    assert all(0 not in c for c in chunks[1:])  # the late job left the later chunks
    assert late.reply is not None and late.reply.error.startswith("timeout")
    assert fine.reply is not None and fine.reply.ok and gw.counters.timeouts == 1


def test_a_deadline_is_checked_between_calls() -> None:
    """A job whose deadline passes while its batch runs is answered 'timeout' before the batch
    ends and its remaining circuits are dropped from the later calls. (The call-by-call path, as
    for a QPU: a simulating backend runs all of a batch's calls at once, in milliseconds.)"""
    gw = Gateway(load_chip("aspen-8"), make_backend("sampled", None, 0))
    gw.backend.simulates = False
    calls = []
    run = gw.backend.run

    def slow(call, shots):  # the first call outlasts the short job's deadline
        calls.append(len(call.slots))
        if len(calls) == 1:
            short.job = replace(short.job, deadline_ms=1.0)
        return run(call, shots)

    gw.backend.run = slow  # type: ignore[method-assign]
    short = gw.submit(_job(2, 6, 50, job_id="short"))
    long = gw.submit(_job(1, 6, 50, job_id="long", client="b"))
    gw.process_pending()
    assert short.reply is not None and short.reply.error.startswith("timeout")
    assert long.reply is not None and long.reply.ok
    circuits_long = 1 * 36 * 2
    assert gw.counters.circuits < 3 * 36 * 2 and gw.counters.circuits >= circuits_long


class _Reply:
    def __init__(self, data: bytes) -> None:
        self.ok = _Sample(JOBS, data)


def test_a_query_to_a_gateway_that_went_away_is_given_up_and_sent_again() -> None:
    """A gateway's token going away (its DELETE sample) abandons the jobs sent before it: their
    queries, never answered nor closed, end as "no answer" (a retry) instead of blocking until
    their timeout; a job sent after it waits for its answer as before."""
    import threading

    import zenoh

    from common.quantum.remote import NO_ANSWER

    client = GatewayClient(None, RUN, JobOptions("line6", timeout_s=600.0), AUTH, "a0")  # type: ignore[arg-type]
    before = _Replies()  # a query in flight to the gateway that dies: nothing comes, nor its end
    before.gone_at_send = client.gateways_gone
    gone = type("S", (), {"kind": zenoh.SampleKind.DELETE, "key_expr": keys.alive(RUN, "gateway", "0")})()
    client._on_gateway_liveliness(gone)  # type: ignore[arg-type]
    client._on_gateway_liveliness(type("S", (), {"kind": zenoh.SampleKind.PUT})())  # type: ignore[arg-type]
    assert client.gateways_gone == 1
    got: list[Any] = []
    worker = threading.Thread(target=lambda: got.append(client._collect("j", before, (2, 5, 3))), daemon=True)
    worker.start()
    worker.join(60)  # a hang detector, not a time bound: without the liveliness check it waits 600 s
    assert got == [("retry", NO_ANSWER)]
    after = _Replies()
    after.gone_at_send = client.gateways_gone
    v = torch.zeros(2, 5, 5, 2, dtype=torch.float64)
    after._q.put(_Reply(A0.seal(JOBS, QpuReply("j", True, values=v, stderr=v).encode())))
    assert client._collect("j", after, (2, 5, 3))[0] == "ok"


@settings(max_examples=60, deadline=None, suppress_health_check=list(HealthCheck))
@given(st.sampled_from(["values_nan", "values_shape", "stats_list", "error_int", "job_id", "busy", "bad", "ok"]))
def test_fuzzed_replies_are_a_result_a_retry_or_a_gateway_error(how: str) -> None:
    client = GatewayClient(None, RUN, JobOptions("line6"), AUTH, "a0")  # type: ignore[arg-type]
    v = torch.zeros(2, 5, 5, 2, dtype=torch.float64)
    rep: dict[str, Any] = {"job_id": "j", "ok": True, "values": v, "stderr": v}
    if how == "values_nan":
        rep["values"] = torch.full_like(v, math.nan)
    elif how == "values_shape":
        rep["values"] = rep["stderr"] = torch.zeros(2, 4, 4, 2, dtype=torch.float64)
    elif how == "job_id":
        rep["job_id"] = "other"
    elif how in ("busy", "bad"):
        rep = {"job_id": "j", "ok": False, "error": "busy: retry later" if how == "busy" else "bad job: no"}
    body = QpuReply(**rep).encode()
    if how == "stats_list":
        obj = msgpack.unpackb(body, raw=False)
        obj["stats"] = [1, 2]
        body = msgpack.packb(obj, use_bin_type=True)
    elif how == "error_int":
        obj = msgpack.unpackb(body, raw=False)
        obj["error"] = 5
        body = msgpack.packb(obj, use_bin_type=True)
    try:
        outcome, value = client._collect("j", _Replies.of([_Reply(A0.seal(JOBS, body))]), (2, 5, 3))
    except GatewayError:
        assert how in ("values_shape", "bad")
        return
    assert (outcome == "ok") == (how == "ok")
    assert len(client.history) == (1 if how == "ok" else 0)


def test_acks_stay_bounded_over_5000_actor_incarnations() -> None:
    """5,000 incarnations of restarted actors, and one live actor sending all along: the learner's
    acknowledgements keep the newest ACK_WINDOW entries, the live actor's among them with its
    newest sequence number, and the message still decodes at an actor (MAX_ACKS)."""
    from common.wire.messages import MAX_ACKS
    from learner.distributed import ACK_WINDOW, note_ack

    acks: dict[str, int] = {}
    for inc in range(5000):
        note_ack(acks, f"a1:{inc}", 3)
        note_ack(acks, "a0:11", inc)
    assert len(acks) == ACK_WINDOW <= MAX_ACKS
    assert acks["a0:11"] == 4999 and "a1:4999" in acks and "a1:0" not in acks
    note_ack(acks, "a0:11", 7)  # an older number never lowers the acknowledgement
    assert acks["a0:11"] == 4999
    got = AckMessage.decode(AckMessage(9, acks).encode())
    assert got.acks == acks


# --------------------------------------------------------------------------- the learner's queues
def test_each_actor_id_gets_its_credit_and_its_turn() -> None:
    """The Zenoh callback screens (size, tag, replays) and queues per actor id at most `credit`
    deep; the loop serves the ids in turn, so a flood from a0 takes a0's credit and nothing more."""
    from learner.distributed import SourceOptions, ZenohSource

    src = ZenohSource(CFG, None, RUN, AUTH, lambda what: None, SourceOptions(credit=2))  # type: ignore[arg-type]
    k0, k1 = keys.rollouts(RUN, "a0"), keys.rollouts(RUN, "a1")
    flood = [A0.seal(k0, replace(_GENUINE, seq=i).encode()) for i in range(6)]
    for p in flood:
        src._on_rollout(_Sample(k0, p))  # type: ignore[arg-type]
    src._on_rollout(_Sample(k0, flood[0]))  # type: ignore[arg-type]  # a replay: no queue place
    other = [AUTH.for_identity("a1").seal(k1, replace(_GENUINE, actor="a1", seq=i).encode()) for i in range(2)]
    for p in other:
        src._on_rollout(_Sample(k1, p))  # type: ignore[arg-type]
    src._on_rollout(_Sample(k1, b"\x00" * (src.intake.max_bytes + 1)))  # type: ignore[arg-type]
    src._on_rollout(_Sample(k1, b"unsealed"))  # type: ignore[arg-type]
    served = [src._take(0.0) for _ in range(5)]
    assert [s[0] if s else None for s in served] == [k0, k1, k0, k1, None]
    assert [s[1] for s in served if s] == [AUTH.for_identity(keys.last_chunk(k)).open(k, p) for k, p in
                                          ((k0, flood[0]), (k1, other[0]), (k0, flood[1]), (k1, other[1]))]
    assert src.intake.to_dict()["rejected"] == {"over_credit": 4, "oversized": 1, "unauthenticated": 1}
    assert src.intake.duplicates == 1


def test_the_learners_queues_hold_at_most_max_sources_actor_ids() -> None:
    """1,524 actor ids with a batch each: MAX_SOURCES (1,024) queued, the rest counted as overflow
    (nothing kept of them); served in turn, the queues empty and their ids forgotten."""
    from learner.distributed import MAX_SOURCES, SourceOptions, ZenohSource

    src = ZenohSource(CFG, None, RUN, AUTH, lambda what: None, SourceOptions(credit=2))  # type: ignore[arg-type]
    ids = [f"x{i}" for i in range(MAX_SOURCES + 500)]
    for actor in ids:
        k = keys.rollouts(RUN, actor)
        payload = AUTH.for_identity(actor).seal(k, replace(_GENUINE, actor=actor).encode())
        src._on_rollout(_Sample(k, payload))  # type: ignore[arg-type]
    assert len(src._queues) == len(src._turns) == MAX_SOURCES and src.counters.overflow == 500
    served = [src._take(0.0) for _ in range(MAX_SOURCES + 1)]
    assert [keys.last_chunk(s[0]) for s in served[:-1] if s] == ids[:MAX_SOURCES] and served[-1] is None
    assert not src._queues and not src._turns


def test_an_identity_key_speaks_for_its_identity_alone() -> None:
    """An actor given its own key (launch.local's) seals and asks as itself; it cannot derive or use
    another identity's key, and a holder of the run secret checks what it says."""
    from common.errors import ConfigError
    from common.wire.auth import RunAuth as Auth

    a0 = Auth.from_identity(AUTH.identity_text("a0"), "test")
    assert a0.identity == "a0" and not a0.holds_run_secret and a0.for_identity("a0") is a0
    with pytest.raises(WireError, match="holds the key of 'a0' only"):
        a0.for_identity("a1")
    with pytest.raises(ConfigError, match="needs the run secret"):
        a0.identity_text("a1")
    payload = a0.seal(KEY, b"batch")
    assert AUTH.for_identity("a0").open(KEY, payload) == b"batch"
    with pytest.raises(WireError):
        AUTH.for_identity("a1").open(KEY, payload)
    wkey = keys.weights(RUN)
    assert AUTH.check_query(wkey, a0.query_token(wkey)) == "a0"  # who asked, authenticated
    other = Auth(bytes(32), "a0")  # a made-up key for a0
    with pytest.raises(WireError):
        AUTH.check_query(wkey, other.query_token(wkey))
    with pytest.raises(WireError):
        AUTH.check_query(wkey, a0.query_token(keys.baseline(RUN)))  # a token is for one key


def test_a_gateway_share_is_bound_to_the_key_that_sealed_the_job() -> None:
    """Rotating client ids buys no share: a job naming client "a0-2" but sealed with a0's key is
    refused as unauthenticated (only a holder of the run secret could derive a0-2's key)."""
    gw = Gateway(load_chip("aspen-8"), make_backend("exact", None, 0))
    srv = GatewayServer(gw, AUTH)
    for i, client in enumerate(("a0", "a0-2", "a0-3")):
        q = _Query(JOBS, A0.seal(JOBS, _job(1, 3, 0, client=client, job_id=f"r{i}").encode()))
        srv.on_query(q)
        rep = QpuReply.decode(AUTH.for_identity(client).open(JOBS, q.replies[0])) if q.replies else None
        if client == "a0":
            assert not q.replies and gw.queued == 1  # queued, answered once processed
        else:
            assert rep is not None and not rep.ok and rep.error.startswith("unauthenticated")
    assert gw.counters.unauthenticated == 2
    assert gw.admission.client_work == {"a0": job_work(circuit_count(_job(1, 3, 0)), 0)}


def test_an_actor_without_a_gateway_sends_the_paper_models_baseline_episodes_and_they_pass() -> None:
    """The paper's quantum model and sampled baseline, no gateway: the actor sends its baseline
    episodes (their heads are exact, so checkable) and the learner's check accepts them."""
    cfg = small_config("paper", warmup_epochs=0)
    assert cfg.model.quantum_heads > 0 and cfg.train.baseline_decode == "sample"
    torch.manual_seed(3)
    policy = AttentionModel(cfg)
    a = Actor(None, ActorOptions(RUN, "a0", 11), cfg, auth=AUTH)  # type: ignore[arg-type]
    for kind, key in (("policy", keys.weights(RUN)), ("baseline", keys.baseline(RUN))):
        msg = WeightsMessage(kind, 1, cfg.model_hash(), 1, policy.state_dict(), True, cfg.to_dict())
        assert a._offer(AUTH.seal(key, msg.encode()), key)
    assert a.core.apply_pending() and a.core.baseline is not None and not a.core.baseline_on_gateway
    batch = a.core.rollout(0, torch.Generator().manual_seed(0))
    assert batch.baseline_actions is not None and batch.baseline_version == 1
    frozen = a.core.baseline
    intake = Intake(cfg, AUTH, max_lag=4, baseline=lambda: BaselineRef(frozen, 1, "sample"))
    assert intake.admit(A0.seal(KEY, batch.encode()), KEY, 1).outcome == "accepted"
    assert intake.verified_baselines == 1


def test_a_lagged_batch_is_weighted_by_the_learners_own_likelihood_never_the_claim() -> None:
    """The distributed source recomputes a lagged batch's behaviour log-likelihood under the weights
    it published as the batch's version: a forged claim (inside the plausible range) changes
    nothing; the value equals the actor's own step-by-step sampling likelihood (an independent
    computation); a batch of the current version is on-policy; a version this learner life never
    published is stale."""
    from learner.distributed import ZenohSource

    cfg = _cfg()
    core = LearnerCore(cfg)
    core.begin_epoch()
    frozen = core.baseline.frozen_policy()
    assert frozen is not None
    frozen.load_state_dict(BASELINE.state_dict())
    src = ZenohSource(cfg, None, RUN, AUTH, lambda what: None)  # type: ignore[arg-type]
    src._core = core
    src.intake.baseline = core.baseline_ref
    v0 = copy.deepcopy(core.policy)
    src.published.record(0, core.policy)  # what publish() records
    honest, other = genuine(0, cfg, v0), genuine(1, cfg, v0)
    forged = replace(other, log_likelihood=other.log_likelihood * 0.5)  # the actor's claim, halved
    first = src.admit(genuine(2, cfg, v0).encode(), KEY, 0.0)  # a body as the screen hands it on
    assert first is not None and first.behaviour_ll is None  # version 0 at version 0: on-policy
    core.update(first)
    src.published.record(1, core.policy)
    assert core.version == 1 and src.published.versions() == [0, 1]
    lagged = [src.admit(b.encode(), KEY, 0.0) for b in (honest, forged)]
    for r, true in zip(lagged, (honest, other)):
        assert r is not None and r.behaviour_ll is not None
        assert torch.allclose(r.behaviour_ll, true.log_likelihood, atol=1e-3, rtol=1e-4)
    assert not torch.allclose(lagged[1].behaviour_ll, forged.log_likelihood, atol=1e-1)  # type: ignore[union-attr]
    s = core.update(lagged[1])  # type: ignore[arg-type]
    assert s.lag == 1 and 0.0 < s.importance <= 1.0
    assert src.published.recomputed == 2

    class _Puts:  # the stale batch is acknowledged: its put recorded
        def __init__(self) -> None:
            self.keys: list[str] = []

        def put(self, key: str, payload: bytes) -> None:
            self.keys.append(key)

    puts = _Puts()
    fresh = ZenohSource(cfg, puts, RUN, AUTH, lambda what: None)  # type: ignore[arg-type]  # a restarted learner
    fresh._core = core
    fresh.intake.baseline = core.baseline_ref
    fresh.published.record(1, core.policy)
    assert fresh.admit(genuine(3, cfg, v0).encode(), KEY, 0.0) is None
    assert fresh.intake.stale == 1 and fresh.published.recomputed == 0 and puts.keys == [keys.acks(RUN)]

    def broken(*args: Any) -> None:
        raise RuntimeError("a bug of ours")

    fresh.published.log_likelihood = broken  # type: ignore[method-assign]
    assert fresh.admit(genuine(4, cfg, v0).encode(), KEY, 0.0) is None  # refused, never raised
    assert fresh.intake.rejected["internal"] == 1 and puts.keys == [keys.acks(RUN)] * 2

    # a learner resumed from src's checkpoint refuses a replay of a batch src trained on (seq 2)
    resumed = ZenohSource(cfg, puts, RUN, AUTH, lambda what: None)  # type: ignore[arg-type]
    resumed._core = core
    resumed.intake.baseline = core.baseline_ref
    resumed.published.record(1, core.policy)
    resumed.load_state_dict(src.state_dict())
    assert resumed.admit(genuine(2, cfg, v0).encode(), KEY, 0.0) is None and resumed.intake.duplicates == 1


def test_the_gateways_secret_checks_its_clients_and_speaks_for_no_actor() -> None:
    """The QPU gateway holds its service's secret, not the run secret: an actor's identity (both
    of its keys, as launch.local and `python -m common.wire.auth` write it) seals jobs the gateway
    opens and opens its replies; the gateway can derive every client's job key but no key the
    learner checks rollouts by, and its identity keys are not the actors' rollout keys."""
    from common.errors import ConfigError
    from common.wire.auth import QPU
    from common.wire.auth import RunAuth as Auth

    gateway = Auth.from_text(AUTH.service_text(QPU), "the gateway's secret")
    a0 = Auth.from_identity(AUTH.identity_text("a0"), "a0's identity")
    job = _job(1, 3, 100, client="a0").encode()
    sealed = a0.for_service(QPU).seal(JOBS, job)
    assert gateway.for_identity("a0").open(JOBS, sealed) == job  # the gateway checks a0's jobs
    assert AUTH.for_service(QPU).for_identity("a0").open(JOBS, sealed) == job  # as the run secret's holder derives
    with pytest.raises(WireError):
        AUTH.for_identity("a0").open(JOBS, sealed)  # a0's rollout key is another key
    forged = gateway.for_identity("a0").seal(KEY, genuine(7).encode())  # the gateway speaking for a0
    intake = Intake(CFG, AUTH, max_lag=4, baseline=baseline_ref)
    assert intake.screen(KEY, forged) is None and intake.rejected["unauthenticated"] == 1
    with pytest.raises(ConfigError, match="needs the run secret"):
        gateway.for_identity("a0").identity_text("a0")
    old = Auth.from_identity(f"a0:{'11' * 32}", "an identity without a gateway key")
    with pytest.raises(ConfigError, match="holds no key for the qpu service"):
        old.for_service(QPU)
    for bad in (f"a0:{'11' * 32},x:{'22' * 32}", f"a0:{'11' * 32},qpu:12", "a0"):
        with pytest.raises(ConfigError, match="not an identity key"):
            Auth.from_identity(bad, "a file")


def test_seen_batches_stay_bounded_and_still_refuse_every_replay_they_must() -> None:
    """100,000 batches of one source: at most 2 x SEEN_WINDOW numbers kept, and every number up to the
    newest still counts as seen (below the window by the floor); 20,000 sources at advancing
    versions: those past the lag forgotten (a replay of theirs is stale by its own version), the rest
    capped at MAX_SEEN_SOURCES, least recent first; the state survives a checkpoint round trip."""
    from learner import intake as intake_mod
    from learner.intake import SEEN_WINDOW, SeenBatches

    seen = SeenBatches()
    for q in range(100_000):
        seen.add("a0:1", q, policy_version=q // 10, version=q // 10, max_lag=4)
    (kept,) = seen.sources().values()
    assert len(kept) <= 2 * SEEN_WINDOW and kept[-1] == 99_999
    assert all(seen.has("a0:1", q) for q in (0, 1, 50_000, 99_999)) and not seen.has("a0:1", 100_000)
    assert not seen.has("a0:2", 0)
    for i in range(20_000):  # one batch per incarnation, the learner's version advancing
        seen.add(f"b:{i}", 0, policy_version=i // 100, version=i // 100, max_lag=4)
    assert len(seen) <= 5 * 100 + 1024  # the recent ones (and those since the last sweep)
    assert seen.has("b:19999", 0) and not seen.has("b:0", 0)  # b:0's batch is 195 versions stale
    again = SeenBatches()
    again.load_state_dict(seen.state_dict())
    assert again.sources() == seen.sources() and again.has("a0:1", 0)
    capped = SeenBatches()
    old = intake_mod.MAX_SEEN_SOURCES
    intake_mod.MAX_SEEN_SOURCES = 100
    try:
        for i in range(1000):  # all at one version: only the cap bounds them
            capped.add(f"c:{i}", 0, policy_version=0, version=0, max_lag=4)
    finally:
        intake_mod.MAX_SEEN_SOURCES = old
    assert len(capped) == 100 and capped.has("c:999", 0) and not capped.has("c:0", 0)


def test_the_per_source_counts_stay_bounded_under_a_flood_of_incarnations(monkeypatch: pytest.MonkeyPatch) -> None:
    """Beyond MAX_RECEIVED_SOURCES sources the least recently counted are folded into one number:
    the total is kept, the memory is not unbounded, the recent sources stay counted one by one."""
    from learner import distributed
    from learner.distributed import IntakeCounters

    monkeypatch.setattr(distributed, "MAX_RECEIVED_SOURCES", 100)
    c = IntakeCounters()
    for i in range(5000):
        c.count_received(f"a0:{i}")
        if i % 7 == 0:
            c.count_received("a1:1")  # a long-lived source, counted often, stays
    assert len(c.received) == 100 and c.received["a1:1"] == 715 and "a0:0" not in c.received
    assert sum(c.received.values()) + c.received_earlier == 5000 + 715


def test_the_alive_actors_stay_bounded_under_a_flood_of_tokens() -> None:
    """MAX_ALIVE ids tracked at most (the real bound, thousands of keys); ids beyond are counted,
    one that left frees its place, one already tracked is never refused."""
    from learner.distributed import MAX_ALIVE, AliveActors

    alive = AliveActors()
    for i in range(MAX_ALIVE + 3000):
        alive.joined(f"x{i}")
    assert len(alive) == MAX_ALIVE and alive.untracked == 3000 and "x0" in alive.ids
    assert alive.joined("x0") and alive.untracked == 3000  # already tracked: its token again
    alive.left("x1")
    assert alive.joined("late") and not alive.joined("later") and len(alive) == MAX_ALIVE
    for i in range(MAX_ALIVE + 3000):
        alive.left(f"x{i}")
    assert alive.ids == {"late"}


def test_the_screens_memory_of_payloads_and_the_published_versions_stay_bounded() -> None:
    """RECENT payload tags at the screen (5,096 distinct batches: the oldest forgotten, so a replay
    of it reaches the seen-set, the second line); the published policies at max_lag + 1 versions."""
    from learner.core import LearnerCore
    from learner.distributed import PublishedPolicies
    from learner.intake import RECENT, Intake

    intake, k0 = Intake(CFG, AUTH), keys.rollouts(RUN, "a0")
    payloads = [A0.seal(k0, replace(_GENUINE, seq=i).encode()) for i in range(RECENT + 1000)]
    assert all(intake.screen(k0, p) is not None for p in payloads)
    assert len(intake._recent) == RECENT and intake.duplicates == 0
    assert intake.screen(k0, payloads[-1]) is None and intake.duplicates == 1  # remembered: a duplicate
    assert intake.screen(k0, payloads[0]) is not None  # forgotten here; the seen-set refuses it
    published, policy = PublishedPolicies(max_lag=4), LearnerCore(CFG).policy
    for v in range(21):
        published.record(v, policy)
    assert published.versions() == [16, 17, 18, 19, 20]
