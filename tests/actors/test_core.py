"""actors/core.py without Zenoh: which weights it takes and loads, learner lives, one batch."""

from __future__ import annotations

import torch

from actors.core import ActorCore
from common.model.policy import AttentionModel
from common.vrp.generate import actor_data_seed, training_batch
from common.wire.messages import WeightsMessage
from tests.helpers import small_config

CFG = small_config("kool-cvrp20")


def _body(kind: str, version: int, model: AttentionModel, needed: bool = False) -> bytes:
    return WeightsMessage(kind, version, CFG.model_hash(), 0, model.state_dict(), needed, CFG.to_dict()).encode()


def test_the_newest_life_and_version_win_and_only_fitting_weights_load() -> None:
    torch.manual_seed(0)
    a, b = AttentionModel(CFG), AttentionModel(CFG)
    core = ActorCore("a0", 7, small_config("kool-cvrp20"))
    assert core.offer(_body("policy", 3, a), 0, "policy") and core.pending_version() == 3
    assert core.offer(_body("policy", 2, b), 0, "policy") and core.pending_version() == 3  # older: not taken
    assert not core.offer(_body("baseline", 4, b), 0, "policy")  # the wrong kind for its key
    assert core.apply_pending() and core.version == 3 and core.pending_version() == -1
    assert all(torch.equal(core.policy.state_dict()[k], v) for k, v in a.state_dict().items())  # type: ignore[union-attr]
    assert core.offer(_body("policy", 1, b), 1, "policy")  # a restarted learner: lower version, newer life
    assert core.apply_pending() and core.version == 1 and core.learner_life == 1
    assert not core.offer(_body("policy", 9, a), 0, "policy")  # an earlier life: refused
    assert not core.note_ack(0, 9) and core.note_ack(1, 1) and core.acked_version == 1
    bad = AttentionModel(CFG)
    with torch.no_grad():
        next(bad.parameters()).fill_(float("nan"))
    assert core.offer(_body("policy", 2, bad), 1, "policy")
    assert not core.apply_pending() and core.version == 1  # non-finite: not loaded
    assert core.rejected == {"weights": 3, "acks": 1}


def test_a_batch_is_the_instances_of_its_data_seed_with_the_baseline_when_asked() -> None:
    torch.manual_seed(1)
    model = AttentionModel(CFG)
    core = ActorCore("a0", 7, small_config("kool-cvrp20"))
    core.offer(_body("policy", 5, model, needed=True), 0, "policy")
    core.offer(_body("baseline", 4, model), 0, "baseline")
    core.apply_pending()
    batch = core.rollout(3, torch.Generator().manual_seed(0))
    seed = actor_data_seed(CFG.train.seed, "a0", 7, 3)
    assert batch.data_seed == seed and batch.policy_version == 5 and batch.baseline_version == 4
    assert torch.equal(batch.inst.locs, training_batch(CFG, seed).locs)
    assert batch.baseline_cost is not None and batch.baseline_actions is not None


def test_unacked_batches_give_the_credit_and_the_resends_within_their_bound() -> None:
    """Credit: batch `seq` waits while `max_inflight` are unacknowledged. Resends: the kept payloads
    above the newest ack, oldest first; acknowledged ones and those far past the window dropped."""
    from actors.core import UNACKED_SLACK, Unacked

    u = Unacked(max_inflight=2)
    assert not u.waiting(0) and not u.waiting(1) and u.waiting(2)
    for seq in range(3):
        u.sent(seq, f"b{seq}".encode())
    u.ack(0)
    assert not u.waiting(2) and u.waiting(3)
    assert u.to_resend() == [b"b1", b"b2"] and u.resent == 2
    u.ack(1)
    u.ack(0)  # an older ack changes nothing
    assert u.acked == 1 and u.to_resend() == [b"b2"]
    for seq in range(3, 100):  # sent "anyway" without acks: the memory stays bounded
        u.sent(seq, b"x")
    assert len(u.to_resend()) == 2 + UNACKED_SLACK + 1
