"""Baseline rules on constructed sequences, and the baselines' state round trip."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from common.model.policy import AttentionModel
from common.vrp import generate
from common.vrp.generate import baseline_uniforms
from learner.baselines import ExponentialBaseline, RolloutBaseline, WarmupBaseline, paper_rule, ttest_rule
from learner.reinforce import learning_rate, reinforce_loss
from tests.helpers import small_config


def run_paper_rule(shares: list[float]) -> list[int]:
    updates, consecutive = [], 0
    for e, s in enumerate(shares):
        up, consecutive = paper_rule(s, consecutive)
        if up:
            updates.append(e)
    return updates


def test_paper_rule_ten_consecutive_epochs_above_half() -> None:
    assert run_paper_rule([0.55] * 9) == []
    assert run_paper_rule([0.55] * 10) == [9]
    assert run_paper_rule([0.55] * 20) == [9, 19]  # the streak restarts after an update
    assert run_paper_rule([0.55] * 5 + [0.5] + [0.55] * 9) == []  # 50 % exactly breaks the streak


def test_paper_rule_any_epoch_above_seventy_percent() -> None:
    assert run_paper_rule([0.2, 0.71, 0.3]) == [1]
    assert run_paper_rule([0.7]) == []


def test_ttest_rule_on_synthetic_costs() -> None:
    rng = np.random.default_rng(0)
    base = rng.normal(10, 1, 2000)
    better = base - 0.05 + rng.normal(0, 0.2, 2000)
    same = base + rng.normal(0, 0.2, 2000)
    worse = base + 0.05 + rng.normal(0, 0.2, 2000)
    up, p = ttest_rule(better, base)
    assert up and p < 1e-6
    assert not ttest_rule(worse, base)[0]
    hits = sum(ttest_rule(base + rng.normal(0, 0.2, 2000), base)[0] for _ in range(200))
    assert hits <= 25  # false positive rate near alpha = 5 % under the null
    assert not ttest_rule(same[:2], base[:2] - 1)[0]


def test_exponential_and_warmup_blend() -> None:
    e = ExponentialBaseline(0.8)
    inst = None
    v1 = e.eval(inst, torch.tensor([1.0, 3.0]))  # type: ignore[arg-type]
    v2 = e.eval(inst, torch.tensor([5.0, 5.0]))  # type: ignore[arg-type]
    assert torch.allclose(v1, torch.tensor([2.0, 2.0]))
    assert torch.allclose(v2, torch.tensor([0.8 * 2 + 0.2 * 5] * 2))


def test_rollout_baseline_updates_and_state_round_trip(monkeypatch) -> None:
    cfg = small_config("kool-cvrp20")
    torch.manual_seed(0)
    policy = AttentionModel(cfg)
    drawn: list[int] = []

    def held(k: int):
        drawn.append(k)
        return generate(cfg.problem, 64, 100 + k)

    bl = WarmupBaseline(RolloutBaseline(policy, "ttest", held), 1, 0.8)
    inst = generate(cfg.problem, 16, 1)
    cost = torch.rand(16) * 10
    # Warm-up epoch: the exponential baseline only (alpha 0).
    assert torch.allclose(bl.eval(inst, cost), torch.full((16,), float(cost.mean())))
    # The candidate equals the baseline: zero mean difference, never an update.
    assert not bl.epoch_end(policy, 0)
    assert bl.updates == 0 and bl.alpha == 1.0 and drawn == [0]
    # A different candidate: the decision is exactly the t-test on the held set's greedy costs.
    cand = AttentionModel(cfg)
    held0 = generate(cfg.problem, 64, 100)
    expect, _ = ttest_rule(bl.inner.greedy_costs(cand, held0).numpy(),
                           bl.inner.greedy_costs(bl.inner.policy, held0).numpy())
    assert bl.epoch_end(cand, 1) == expect
    # Forced update: weights copied, the held set drawn afresh.
    monkeypatch.setattr("learner.baselines.ttest_rule", lambda c, b, a=0.05: (True, 0.0))
    assert bl.epoch_end(cand, 2)
    n = bl.updates
    for a, b in zip(bl.inner.policy.state_dict().values(), cand.state_dict().values()):
        assert torch.equal(a, b)
    bl.epoch_end(cand, 3)
    assert drawn[-1] == n
    # With alpha 1 the rollout baseline answers and counts wins.
    out = bl.eval(inst, torch.zeros(16))
    assert torch.allclose(out, bl.inner.greedy_costs(bl.inner.policy, inst)) and bl.win_share() == 1.0
    state = bl.state_dict()
    other = WarmupBaseline(RolloutBaseline(AttentionModel(cfg), "ttest", held), 1, 0.8)
    other.load_state_dict(state)
    a = bl.inner.greedy_costs(bl.inner.policy, held0)
    b = other.inner.greedy_costs(other.inner.policy, held0)
    assert torch.equal(a, b) and other.updates == bl.updates and other.alpha == 1.0


def test_reinforce_loss_and_schedule() -> None:
    ll = torch.tensor([-1.0, -2.0], requires_grad=True)
    loss = reinforce_loss(torch.tensor([3.0, 1.0]), torch.tensor([2.0, 2.0]), ll)
    loss.backward()
    assert loss.item() == (1 * -1 + -1 * -2) / 2
    assert torch.allclose(ll.grad, torch.tensor([0.5, -0.5]))
    cfg = small_config("paper").train
    assert learning_rate(cfg, 0) == cfg.lr
    assert learning_rate(cfg, 90) == learning_rate(cfg, 500) == cfg.lr * cfg.lr_decay**90


def test_weighted_loss_takes_each_advantage_against_the_batchs_other_episodes() -> None:
    # three lagged routes, truncated weights 1, 0.5, 0.25; advantages 3, 1, -1
    cost, bl = torch.tensor([5.0, 3.0, 1.0]), torch.tensor([2.0, 2.0, 2.0])
    w = torch.tensor([1.0, 0.5, 0.25])
    ll = torch.tensor([-1.0, -2.0, -4.0], requires_grad=True)
    reinforce_loss(cost, bl, ll, w).backward()
    adv = torch.tensor([3 - (1 - 1) / 2, 1 - (3 - 1) / 2, -1 - (3 + 1) / 2])  # leave-one-out means
    assert torch.allclose(ll.grad, adv * w / 3)
    # a common offset of the advantages (the policy behind its baseline) moves nothing: without
    # the centring it would push along sum_i w_i grad log p_i, not zero for truncated weights
    for shift in (-7.0, 0.5, 30.0):
        ll2 = ll.detach().clone().requires_grad_(True)
        reinforce_loss(cost, bl + shift, ll2, w).backward()
        assert torch.allclose(ll2.grad, ll.grad)
    # unweighted (on-policy) batches keep the plain estimator, baseline and all
    ll3 = ll.detach().clone().requires_grad_(True)
    reinforce_loss(cost, bl + 1.0, ll3).backward()
    assert torch.allclose(ll3.grad, (cost - bl - 1.0) / 3)


def test_sampled_baseline_episodes_come_from_the_baseline_policy_and_the_batchs_numbers() -> None:
    """train.baseline_decode = sample (the paper): each episode's baseline is one route sampled from
    the baseline policy by inverse CDF from the numbers of the batch's data seed
    (`baseline_uniforms`): the same episodes wherever they are decoded, and a state that needs no
    generator to resume."""
    cfg = small_config("paper")
    assert cfg.train.baseline_decode == "sample"
    torch.manual_seed(0)
    policy = AttentionModel(cfg)
    inst = generate(cfg.problem, 32, 4)

    def held(k: int):
        return generate(cfg.problem, 64, 100 + k)

    bl = RolloutBaseline(policy, "paper", held, decode="sample")
    u = baseline_uniforms(5, inst)
    ref = bl.policy.decode(inst, "sample", uniforms=u)
    cost = torch.full((32,), 1e9)
    got = bl.from_rollout(inst, cost, None, data_seed=5)
    assert torch.equal(got, ref.cost) and bl.win_share() == 0.0
    assert bool(bl.policy.own_choices(inst, ref.actions, "sample", u).all())
    assert not torch.equal(got, bl.greedy_costs(bl.policy, inst))  # not the greedy routes
    assert not torch.equal(bl.episode_costs(inst, 6), got)  # another batch, other numbers
    with pytest.raises(ValueError, match="data seed"):
        bl.episode_costs(inst)
    other = RolloutBaseline(AttentionModel(cfg), "paper", held, decode="sample")
    other.load_state_dict(bl.state_dict())
    assert torch.equal(other.episode_costs(inst, 5), got)  # the weights restored, nothing else needed


def test_paper_presets_follow_the_paper() -> None:
    q, c = small_config("paper"), small_config("paper-classical")
    for cfg in (q, c):
        assert cfg.train.baseline == "paper" and cfg.train.baseline_decode == "sample"
    from common.config import load_config
    full_q, full_c = load_config("paper"), load_config("paper-classical")
    assert (full_q.model.quantum_heads, full_q.model.classical_heads) == (6, 0)
    assert (full_c.model.quantum_heads, full_c.model.classical_heads) == (0, 6)  # "only in H1...H6"
    assert full_q.model.ff_dropout == full_c.model.ff_dropout == 0.1
    assert load_config("kool-cvrp20").train.baseline_decode == "greedy"


def test_a_held_set_across_sizes_pairs_each_instance_with_its_own_baseline_cost(monkeypatch) -> None:
    """held_set may give one batch per size: the t-test sees every instance of every batch, each
    candidate cost beside the baseline's cost of the same instance."""
    cfg = small_config("general-cvrp")
    torch.manual_seed(0)
    policy, cand = AttentionModel(cfg), AttentionModel(cfg)
    sets = [generate(cfg.problem, 9, 31, n=8), generate(cfg.problem, 7, 32, n=21)]
    bl = RolloutBaseline(policy, "ttest", lambda k: sets)
    seen: list[tuple[np.ndarray, np.ndarray]] = []

    def rule(c, b, a=0.05):  # type: ignore[no-untyped-def]
        seen.append((c, b))
        return False, 1.0

    monkeypatch.setattr("learner.baselines.ttest_rule", rule)
    assert not bl.epoch_end(cand, 0)
    (c, b), = seen
    with torch.no_grad():
        ref_c = torch.cat([cand.eval().decode(s, "greedy").cost for s in sets]).numpy()
        ref_b = torch.cat([bl.policy.decode(s, "greedy").cost for s in sets]).numpy()
    assert c.shape == b.shape == (16,)
    np.testing.assert_allclose(c, ref_c, rtol=1e-6)
    np.testing.assert_allclose(b, ref_b, rtol=1e-6)
    assert not np.allclose(c, b)  # another policy's routes
