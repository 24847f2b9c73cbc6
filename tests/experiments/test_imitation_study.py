"""experiments/imitation_study.py: the policy-guided order of given routes, checked against the
policy's own greedy decode, an independent route cost and the first step's logits; a short run
end to end from a checkpoint; bad arguments refused in one line."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from common.model.policy import AttentionModel
from common.vrp import generate
from common.vrp.env import VRPState
from common.vrp.solution import actions_to_routes
from experiments import imitation_study as study
from tests.helpers import small_config


def policy_and_instances(batch: int = 6):
    cfg = small_config("kool-cvrp20")
    torch.manual_seed(0)
    return AttentionModel(cfg).eval(), generate(cfg.problem, batch, 3)


def sweep_routes(locs: torch.Tensor, demand: torch.Tensor, capacity: float) -> list[list[int]]:
    """Customers by angle around the depot, a new route whenever the next one does not fit."""
    rel = locs[1:] - locs[0]
    order = (torch.atan2(rel[:, 1], rel[:, 0]).argsort() + 1).tolist()
    routes, cur, load = [], [], 0.0
    for c in order:
        if load + float(demand[c]) > capacity:
            routes.append(cur)
            cur, load = [], 0.0
        cur.append(c)
        load += float(demand[c])
    return routes + [cur]


def route_length(locs: torch.Tensor, route: list[int]) -> float:
    stops = [0, *route, 0]
    return sum(math.dist(locs[a].tolist(), locs[b].tolist()) for a, b in zip(stops, stops[1:]))


def test_guided_order_of_the_greedy_routes_is_the_greedy_sequence() -> None:
    policy, inst = policy_and_instances()
    with torch.no_grad():
        greedy = policy.decode(inst, "greedy")
    routes = [actions_to_routes(a.tolist()) for a in greedy.actions]
    acts, cost = study.guided_actions(policy, inst, routes)
    t = greedy.actions.shape[1]
    assert torch.equal(acts[:, :t], greedy.actions) and bool((acts[:, t:] == 0).all())
    assert torch.allclose(cost, greedy.cost)


def test_guided_order_serves_exactly_the_given_routes_entered_where_the_policy_prefers() -> None:
    policy, inst = policy_and_instances()
    routes = [sweep_routes(inst.locs[b], inst.demand[b], float(inst.capacity[b])) for b in range(inst.batch_size)]
    acts, cost = study.guided_actions(policy, inst, routes)

    def canon(rs: list[list[int]]) -> list[tuple[int, ...]]:
        return sorted(min(tuple(r), tuple(r[::-1])) for r in rs)

    state = VRPState.initialize(inst)
    with torch.no_grad():
        logits = policy.next_logits(policy.precompute(policy.encode(inst), inst), state, state.feasible())
    for b, rs in enumerate(routes):
        got = actions_to_routes(acts[b].tolist())
        assert canon(got) == canon(rs)  # the same routes, each whole, in some order and direction
        assert float(cost[b]) == pytest.approx(sum(route_length(inst.locs[b], r) for r in rs), rel=1e-5)
        ends = {e for r in rs for e in (r[0], r[-1])}
        assert float(logits[b, got[0][0]]) == max(float(logits[b, e]) for e in ends)


def test_routes_beyond_the_capacity_are_refused() -> None:
    policy, inst = policy_and_instances(2)
    everyone = [[list(range(1, inst.num_nodes))] for _ in range(2)]  # one route of every customer
    with pytest.raises(ValueError, match="not a feasible solution"):
        study.guided_actions(policy, inst, everyone)


def test_a_short_study_runs_from_a_checkpoint(checkpoint: Path, capsys) -> None:
    """Teacher costs: the polish keeps the better, so never above the augmented greedy's; every
    epoch's row is finite."""
    assert study.main(["--checkpoint", str(checkpoint), "--instances", "4", "--batch", "2", "--polish", "0.05",
                       "--epochs", "1", "--val", "8", "--lr", "1e-5", "--workers", "1"]) == 0
    out = capsys.readouterr().out
    teacher = next(line for line in out.splitlines() if line.startswith("teacher:"))
    words = teacher.replace(",", "").split()
    start, polished = float(words[words.index("greedy") + 1]), float(words[words.index("s") + 1])
    assert "teacher: 4 instances" in teacher and polished <= start + 1e-6
    row = next(line for line in out.splitlines() if line.startswith("| 1e-05 | 0 |"))
    assert all(math.isfinite(float(c.rstrip(" %"))) for c in row.strip("|").split("|")[2:5])


@pytest.mark.parametrize("bad", [["--lr", "x"], ["--lr", "0"], ["--lr", "nan"], ["--polish", "0"], ["--epochs", "0"]])
def test_bad_arguments_are_refused_in_one_line(bad: list[str], capsys) -> None:
    assert study.main(["--checkpoint", "none", *bad]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "imitation_study.py:" in err
