"""The group (leave-one-out) baseline: its groups of symmetric copies, its values, its intake check
and a run that trains with it."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from common.errors import ConfigError
from common.model.policy import AttentionModel
from common.vrp import generate
from common.vrp.env import replay
from common.vrp.generate import training_batch
from common.wire.messages import RolloutBatch
from learner.baselines import GroupBaseline
from learner.core import build_baseline
from learner.intake import Intake, Rejected
from learner.trainer import Trainer
from tests.helpers import small_config


def test_leave_one_out_values_recomputed_by_hand() -> None:
    cost = torch.tensor([4.0, 6.0, 8.0, 2.0, 1.0, 1.0, 1.0, 5.0])
    bl = GroupBaseline(4).from_rollout(None, cost, None)  # type: ignore[arg-type]
    ref = []
    for g in range(2):
        c = cost[4 * g: 4 * g + 4].tolist()
        ref += [(sum(c) - x) / 3 for x in c]  # the mean of the group's other three episodes
    assert torch.allclose(bl, torch.tensor(ref))
    assert float(bl.mean()) == pytest.approx(float(cost.mean()))  # the mean advantage is zero
    b = GroupBaseline(4)
    b.from_rollout(None, cost, None)  # type: ignore[arg-type]
    assert b.win_share() == pytest.approx(5 / 8)  # 4 < 16/3, 2 < 6 and three times 1 < 7/3
    assert b.epoch_end(None, 0) is False and b.updates == 0  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="groups of 4"):
        GroupBaseline(4).from_rollout(None, cost[:6], None)  # type: ignore[arg-type]


def test_a_training_batch_holds_groups_of_symmetric_copies() -> None:
    cfg = small_config("kool-cvrp20", baseline="group", group_size=8, warmup_epochs=0)
    inst = training_batch(cfg, 41)
    base = generate(cfg.problem, 16 // 8, 41)
    assert inst.batch_size == 16 and base.batch_size == 2
    for i in range(2):
        group = inst.index(slice(8 * i, 8 * i + 8))
        assert torch.equal(group.locs[0], base.locs[i])  # the identity first
        assert (group.demand == base.demand[i]).all() and (group.capacity == base.capacity[i]).all()
        d = torch.cdist(group.locs.double(), group.locs.double())
        assert torch.allclose(d, d[:1].expand_as(d), atol=1e-6)  # isometric copies
        assert len({tuple(p) for p in group.locs[:, 1].tolist()}) == 8  # eight different views
    # the same route costs the same on every copy: the group compares routes, not frames
    acts = AttentionModel(cfg).eval().decode(inst.index(slice(0, 1)), "greedy").actions
    costs = replay(inst.index(slice(0, 8)), acts.expand(8, -1)).cost
    assert torch.allclose(costs, costs[:1].expand(8), rtol=1e-5)
    # other baselines: the batch generate draws, bit for bit
    plain = small_config("kool-cvrp20")
    assert torch.equal(training_batch(plain, 41).locs, generate(plain.problem, 16, 41).locs)
    assert isinstance(build_baseline(cfg, AttentionModel(cfg)), GroupBaseline)


@pytest.mark.parametrize("over, msg", [({"group_size": 9}, "group_size"), ({"group_size": 1}, "group_size"),
                                       ({"group_size": 6}, "multiple")])
def test_bad_group_settings_are_one_line_errors(over: dict, msg: str) -> None:
    with pytest.raises(ConfigError, match=msg):
        small_config("kool-cvrp20", baseline="group", **over)


def test_the_intake_refuses_a_batch_not_in_the_runs_groups() -> None:
    cfg = small_config("kool-cvrp20", baseline="group", group_size=4, warmup_epochs=0)
    policy = AttentionModel(cfg)
    intake = Intake(cfg, max_lag=4)

    def batch(inst):  # type: ignore[no-untyped-def]
        with torch.no_grad():
            roll = policy.train().decode(inst, "sample", torch.Generator().manual_seed(0))
        return RolloutBatch("a0", 1, 0, 0, None, inst, roll.actions, roll.cost, roll.log_likelihood, None, 17)

    assert intake.check(batch(training_batch(cfg, 17))).batch.inst.batch_size == 16
    with pytest.raises(Rejected) as exc:  # the seed's instances, but not grouped: not this run's data
        intake.check(batch(generate(cfg.problem, 16, 17)))
    assert exc.value.reason == "wrong_data"


def test_a_run_with_the_group_baseline_trains(tmp_path: Path) -> None:
    cfg = small_config("kool-cvrp20", epochs=2, baseline="group", group_size=4, warmup_epochs=1)
    trainer = Trainer(cfg, tmp_path / "r", progress=False)
    rows = trainer.run()
    assert len(rows) == 2 and all(math.isfinite(r["val_cost"]) for r in rows)
    assert all(r["baseline_updates"] == 0 for r in rows)  # no baseline policy to replace
    # a group's leave-one-out baselines average to its mean cost, so each epoch's do too
    assert all(r["baseline_cost"] == pytest.approx(r["cost"], rel=1e-6) for r in rows)
    assert trainer.core.baseline.frozen_policy() is None and not trainer.core.baseline.needs_rollout
    assert rows[-1]["version"] == 2 * cfg.train.batches_per_epoch
