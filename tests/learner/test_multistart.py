"""Multi-start training (train.baseline = multistart): each instance's episodes start from distinct
first customers the data seed fixes, the forced start is not counted as the policy's choice, the
learner refuses a batch that starts elsewhere, and a serial run trains with it."""

from __future__ import annotations

import math

import pytest
import torch

from common.config import ConfigError, load_config
from common.model.policy import AttentionModel
from common.vrp import replay
from common.vrp.generate import actor_data_seed, training_batch, training_starts
from common.wire import keys
from common.wire.auth import RunAuth
from common.wire.messages import RolloutBatch
from learner.baselines import GroupBaseline
from learner.core import build_baseline
from learner.intake import Intake
from learner.trainer import Trainer
from tests.helpers import small_config

RUN = "multi"
AUTH = RunAuth(bytes(range(32)))


def _cfg(group: int = 4, **train: object):
    cfg = small_config("kool-cvrp20", baseline="multistart", warmup_epochs=0, **train)
    cfg.train.group_size = group
    return cfg.validate()


def test_the_starts_are_distinct_customers_per_group_fixed_by_the_seed() -> None:
    cfg = _cfg(4)
    inst = training_batch(cfg, 5)
    starts = training_starts(cfg, 5, inst)
    assert starts is not None and starts.shape == (cfg.train.batch_size,)
    groups = starts.view(-1, 4)
    assert all(len(set(g.tolist())) == 4 for g in groups)  # distinct within a group
    assert int(starts.min()) >= 1 and int(starts.max()) <= inst.num_nodes - 1
    assert torch.equal(starts, training_starts(cfg, 5, inst))  # the seed fixes them
    assert not torch.equal(starts, training_starts(cfg, 6, training_batch(cfg, 6)))  # type: ignore[arg-type]
    lay = inst.locs.view(-1, 4, inst.num_nodes, 2)  # a group's copies in a row, the same instance
    assert torch.equal(lay, lay[:, :1].expand_as(lay))
    every = _cfg(20, batch_size=40)  # group_size = the customers: each group starts once at each
    starts = training_starts(every, 1, training_batch(every, 1))
    assert starts is not None and all(sorted(g.tolist()) == list(range(1, 21)) for g in starts.view(-1, 20))
    assert training_starts(small_config("kool-cvrp20"), 1, inst) is None


def test_the_forced_start_is_not_counted_and_teacher_forcing_agrees() -> None:
    cfg = _cfg(4)
    cfg.model.ff_dropout = 0.0  # dropout draws a new mask per encoder pass
    torch.manual_seed(0)
    policy = AttentionModel(cfg).double().train()
    inst = training_batch(cfg, 2)
    inst = type(inst)(inst.locs.double(), inst.demand.double(), inst.capacity.double(), inst.split)
    starts = training_starts(cfg, 2, inst)
    with torch.no_grad():
        out = policy.decode(inst, "sample", torch.Generator().manual_seed(1), first=starts, count_first=False)
        counted = policy.decode(inst, "sample", torch.Generator().manual_seed(1), first=starts)
        first_logp = torch.log_softmax(policy.next_logits(policy.precompute(policy.encode(inst), inst),
                                                          _initial(inst), _initial(inst).feasible()), -1)
    assert torch.equal(out.actions[:, 0], starts) and torch.equal(out.actions, counted.actions)
    assert replay(inst, out.actions).valid.all()
    ll = policy.evaluate(inst, out.actions, skip_first=True)
    assert torch.allclose(out.log_likelihood, ll, atol=1e-9)
    # the counted log-likelihood is the uncounted plus the start's own log-probability
    assert torch.allclose(counted.log_likelihood, out.log_likelihood + first_logp.gather(1, starts[:, None])[:, 0],
                          atol=1e-5)


def _initial(inst):  # type: ignore[no-untyped-def]
    from common.vrp.env import VRPState

    return VRPState.initialize(inst)


def test_the_group_baseline_is_the_mean_of_the_others() -> None:
    cfg = _cfg(4)
    bl = build_baseline(cfg, AttentionModel(cfg))
    assert isinstance(bl, GroupBaseline) and not bl.needs_rollout
    cost = torch.arange(8, dtype=torch.float32)
    got = bl.from_rollout(training_batch(cfg, 0).index(slice(0, 8)), cost, None, 0)
    want = torch.tensor([(sum(range(4)) - c) / 3 for c in range(4)] + [(sum(range(4, 8)) - c) / 3 for c in range(4, 8)])
    assert torch.allclose(got, want)


def _batch(cfg, policy: AttentionModel, seq: int, starts_from=None) -> RolloutBatch:  # type: ignore[no-untyped-def]
    seed = actor_data_seed(cfg.train.seed, "a0", 1, seq)
    inst = training_batch(cfg, seed)
    first = training_starts(cfg, seed, inst) if starts_from is None else starts_from
    with torch.no_grad():
        roll = policy.train().decode(inst, "sample", torch.Generator().manual_seed(seq), first=first,
                                     count_first=False)
    return RolloutBatch("a0", 1, seq, 0, None, inst, roll.actions, roll.cost, roll.log_likelihood, None, seed)


def test_the_intake_admits_honest_starts_and_refuses_others() -> None:
    cfg = _cfg(4)
    policy = AttentionModel(cfg)
    intake, key = Intake(cfg, AUTH), keys.rollouts(RUN, "a0")

    def outcome(b: RolloutBatch) -> str:
        return intake.admit(AUTH.for_identity("a0").seal(key, b.encode()), key, 0).outcome

    assert outcome(_batch(cfg, policy, 0)) == "accepted"
    honest = _batch(cfg, policy, 1)
    shifted = honest.actions[:, 0] % (honest.inst.num_nodes - 1) + 1  # every start moved to another customer
    assert outcome(_batch(cfg, policy, 1, starts_from=shifted)) == "wrong_start"
    assert intake.rejected["wrong_start"] == 1
    ones = torch.ones(cfg.train.batch_size, dtype=torch.long)  # every episode from customer 1
    assert outcome(_batch(cfg, policy, 2, starts_from=ones)) == "wrong_start"
    assert intake.rejected["wrong_start"] == 2


def test_a_serial_multistart_run_trains_and_its_log_likelihoods_skip_the_start(tmp_path) -> None:  # type: ignore[no-untyped-def]
    cfg = _cfg(4, epochs=2)
    t = Trainer(cfg, tmp_path / "run", progress=False)
    rows = t.run()
    assert len(rows) == 2 and all(math.isfinite(r["val_cost"]) and math.isfinite(r["loss"]) for r in rows)
    assert t.core.version == 2 * cfg.train.batches_per_epoch and t.core.baseline.updates == 0


def test_a_multistart_group_larger_than_the_instance_is_refused_in_one_line() -> None:
    with pytest.raises(ConfigError, match="train.group_size must be in 2..20"):
        load_config("kool-cvrp20", overrides=["train.baseline=multistart", "train.group_size=32",
                                              "train.batch_size=64"])


def test_an_actors_multistart_batch_starts_where_its_seed_says_and_is_admitted() -> None:
    from actors.core import ActorCore
    from common.wire.messages import WeightsMessage

    cfg = _cfg(4)
    model = AttentionModel(cfg)
    core = ActorCore("a0", 1, cfg)
    body = WeightsMessage("policy", 0, cfg.model_hash(), 0, model.state_dict(), False, cfg.to_dict()).encode()
    assert core.offer(body, 0, "policy") and core.apply_pending()
    batch = core.rollout(4, torch.Generator().manual_seed(0))
    starts = training_starts(cfg, batch.data_seed, batch.inst)
    assert starts is not None and torch.equal(batch.actions[:, 0], starts)
    key = keys.rollouts(RUN, "a0")
    intake = Intake(cfg, AUTH)
    assert intake.admit(AUTH.for_identity("a0").seal(key, batch.encode()), key, 0).outcome == "accepted"
