"""Messages and key expressions: exact round trips; garbage always gives WireError, never a crash."""

from __future__ import annotations

import msgpack
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from common.config import load_config
from common.errors import ConfigError
from common.model.policy import AttentionModel
from common.wire import keys
from common.wire.messages import SCHEMA, AckMessage, QpuJob, QpuReply, RolloutBatch, WeightsMessage, WireError
from tests.helpers import rollout_batch as _batch
from tests.helpers import small_config


def test_rollout_round_trip_is_exact() -> None:
    b = _batch()
    out = RolloutBatch.decode(b.encode())
    assert (out.actor, out.incarnation, out.seq, out.policy_version, out.baseline_version, out.data_seed) == \
        ("a0", 77, 3, 12, 2, 99)
    assert out.inst.split and torch.equal(out.inst.locs, b.inst.locs)
    assert torch.equal(out.inst.demand, b.inst.demand) and torch.equal(out.inst.capacity, b.inst.capacity)
    assert torch.equal(out.actions, b.actions)
    assert torch.equal(out.cost, b.cost) and torch.equal(out.log_likelihood, b.log_likelihood)
    assert out.baseline_cost is not None and b.baseline_cost is not None
    assert torch.equal(out.baseline_cost, b.baseline_cost)


def test_weights_round_trip_loads_into_a_model() -> None:
    cfg = small_config("paper")
    src, dst = AttentionModel(cfg), AttentionModel(cfg)
    msg = WeightsMessage("policy", 5, cfg.model_hash(), 1, src.state_dict(), False, cfg.to_dict())
    out = WeightsMessage.decode(msg.encode())
    assert (out.kind, out.version, out.baseline_version, out.baseline_needed) == ("policy", 5, 1, False)
    assert out.config == cfg.to_dict() and out.config_hash == cfg.model_hash()
    dst.load_state_dict(out.state)
    assert all(torch.equal(a, b) for a, b in zip(src.state_dict().values(), dst.state_dict().values()))
    assert WeightsMessage.peek(msg.encode()) == ("policy", 5)
    assert AckMessage.decode(AckMessage(4, {"a0:1": 3}).encode()).acks == {"a0:1": 3}


def _mutations() -> list[tuple[str, object]]:
    return [("schema", 99), ("type", "weights"), ("seq", -1), ("seq", "3"), ("policy_version", True),
            ("actions", {"dtype": "i16", "shape": [8, 2], "data": b"\x00" * 3}),
            ("locs", {"dtype": "f32", "shape": [8, 15, 3], "data": b"\x00" * (8 * 15 * 3 * 4)}),
            ("demand", {"dtype": "c64", "shape": [1], "data": b"\x00" * 8}),
            ("cost", {"dtype": "f32", "shape": [2 ** 40], "data": b""}),
            ("baseline_version", None), ("split", 1), ("actor", None)]


@pytest.mark.parametrize("field,value", _mutations())
def test_rollout_field_errors_are_named(field: str, value: object) -> None:
    obj = msgpack.unpackb(_batch().encode(), raw=False)
    obj[field] = value
    with pytest.raises(WireError):
        RolloutBatch.decode(msgpack.packb(obj, use_bin_type=True))


def test_out_of_range_actions_and_values_are_rejected() -> None:
    b = _batch()
    bad = [RolloutBatch(b.actor, 1, 0, 0, None, b.inst, b.actions + 100, b.cost, b.log_likelihood, None),
           RolloutBatch(b.actor, 1, 0, 0, None, b.inst, b.actions, b.cost * float("nan"), b.log_likelihood, None),
           RolloutBatch(b.actor, 1, 0, 0, None, b.inst, b.actions, b.cost, -b.log_likelihood + 1, None),
           RolloutBatch(b.actor, 1, 0, 0, 3, b.inst, b.actions, b.cost, b.log_likelihood, None)]
    for m in bad:
        with pytest.raises(WireError):
            RolloutBatch.decode(m.encode())


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_never_crash(data: bytes) -> None:
    for decode in (RolloutBatch.decode, WeightsMessage.decode, AckMessage.decode, QpuJob.decode, QpuReply.decode):
        with pytest.raises(WireError):
            decode(data)


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 4000), st.integers(1, 255))
def test_truncated_or_flipped_payloads_never_crash(cut: int, flip: int) -> None:
    good = _GOOD
    truncated = good[: cut % len(good)]
    with pytest.raises(WireError):
        RolloutBatch.decode(truncated)
    flipped = bytearray(good)
    flipped[cut % len(good)] ^= flip
    try:
        RolloutBatch.decode(bytes(flipped))  # a flip inside tensor data can still be a valid batch
    except WireError:
        pass


_GOOD = _batch().encode()


def test_an_ok_reply_without_values_is_a_wire_error() -> None:
    bad = msgpack.packb({"schema": SCHEMA, "type": "qpu_reply", "job_id": "j", "ok": True}, use_bin_type=True)
    with pytest.raises(WireError, match="qpu_reply.values"):
        QpuReply.decode(bad)


def test_keys_are_one_place_and_reject_wildcards() -> None:
    assert keys.rollouts("r1", "a0") == "qroute/r1/rollouts/a0"
    assert keys.rollouts("r1") == "qroute/r1/rollouts/*"
    assert keys.alive("r1", "learner", "0") == "qroute/r1/alive/learner/0"
    assert keys.weights("r1") == "qroute/r1/weights" and keys.qpu_jobs("r1") == "qroute/r1/qpu/jobs"
    for bad in ("a/b", "*", "x y", "", "$x"):
        with pytest.raises(ConfigError):
            keys.rollouts("r1", bad)
    assert SCHEMA == 1
    assert load_config("paper").model_hash() != load_config("paper-classical").model_hash()


def test_seed_streams_are_fixed_whatever_type_names_the_tag() -> None:
    """The seed tags decide every run's data: the values (pinned here) must never move, and an
    IntEnum tag must give what its plain value gives (repr of an enum member differs)."""
    from common.vrp import stream_seed
    from common.wire.protocol import Stream

    assert stream_seed(1234, Stream.DATA, 0, 0) == stream_seed(1234, 0, 0, 0) == 6474537224674545341
    assert stream_seed(1234, Stream.ACTOR_DATA, 77, 3, 5) == 1263130189995896834
    assert stream_seed(0, Stream.EVAL) == 4628808287137726864
    assert len({int(s) for s in Stream}) == len(Stream)  # no two streams share a tag


def test_the_learners_final_word_round_trips_and_is_a_boolean_or_refused() -> None:
    """`final` is sent only when true (an older reader's message is unchanged) and read as a bool only."""
    import msgpack

    assert AckMessage.decode(AckMessage(7, {"a0:1": 3}, final=True).encode()) == AckMessage(7, {"a0:1": 3}, True)
    assert "final" not in msgpack.unpackb(AckMessage(7, {}).encode())
    assert AckMessage.decode(AckMessage(7, {}).encode()).final is False
    for bad in (1, "yes", None, [True]):
        raw = msgpack.packb({"schema": SCHEMA, "type": "acks", "version": 7, "acks": {}, "final": bad})
        with pytest.raises(WireError, match="final must be a boolean"):
            AckMessage.decode(raw)
