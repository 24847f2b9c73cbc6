"""The batched env: masks, deliveries and costs under random feasible policies."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from common.errors import InfeasibleSolution
from common.vrp import Instances, VRPState, check_solution, replay, tour_length


def random_instances(seed: int, b: int, n: int, cap: int, hi: int, split: bool) -> Instances:
    g = torch.Generator().manual_seed(seed)
    locs = torch.rand(b, n + 1, 2, generator=g)
    demand = torch.randint(1, hi + 1, (b, n + 1), generator=g).float()
    demand[:, 0] = 0
    return Instances(locs, demand, torch.full((b,), float(cap)), split)


def infeasible_reason(state: VRPState, b: int, a: int) -> str | None:
    """Independent statement of the rules, for one episode and one candidate action."""
    rem = state.remaining[b]
    load = float(state.load_left[b])
    cur = int(state.current[b])
    if a == 0:
        return "depot after depot" if cur == 0 and float(rem.sum()) > 0 else None
    if a == cur:
        return "stay"
    if rem[a] <= 0:
        return "served"
    if load <= 0:
        return "empty"
    if not state.inst.split and rem[a] > load:
        return "split"
    return None


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 8), cap=st.integers(3, 12), hi=st.integers(1, 20),
       split=st.booleans())
def test_random_policies_respect_rules(seed: int, n: int, cap: int, hi: int, split: bool) -> None:
    """Masks allow exactly the feasible moves; episodes end served; env cost = validator cost."""
    if not split:
        hi = min(hi, cap)
    inst = random_instances(seed, 6, n, cap, hi, split)
    state = VRPState.initialize(inst)
    g = torch.Generator().manual_seed(seed + 1)
    actions = []
    for _ in range(200):
        if state.all_finished():
            break
        mask = state.feasible()
        for b in range(inst.batch_size):
            if bool(state.finished()[b]):
                continue
            for a in range(inst.num_nodes):
                assert bool(mask[b, a]) == (infeasible_reason(state, b, a) is None), (b, a)
        assert mask.any(-1).all(), "a state with no feasible move"
        a = torch.multinomial(mask.float(), 1, generator=g).squeeze(1)
        actions.append(a)
        state = state.update(a)
    assert state.all_finished()
    assert float(state.remaining.sum()) == 0.0
    acts = torch.stack(actions, 1)
    for b in range(inst.batch_size):
        ref = check_solution(inst.locs[b].double().numpy(), inst.demand[b].numpy(), cap, acts[b].tolist(), split)
        assert abs(ref - float(state.cost()[b])) < 1e-4
    assert torch.allclose(tour_length(inst.locs, acts), state.cost(), atol=1e-5)
    traj = replay(inst, acts)
    assert bool(traj.valid.all())
    assert torch.allclose(traj.cost, state.cost())


def test_split_delivery_amounts() -> None:
    """A demand of 2.3 capacities is served in three visits: 1, 1, 0.3 (exact in units)."""
    inst = Instances(torch.tensor([[[0.0, 0.0], [1.0, 0.0]]]), torch.tensor([[0.0, 23.0]]), torch.tensor([10.0]),
                     True)
    s = VRPState.initialize(inst)
    seen = []
    for a in [1, 0, 1, 0, 1, 0]:
        s = s.update(torch.tensor([a]))
        seen.append((float(s.remaining[0, 1]), float(s.load_left[0])))
    assert seen == [(13, 0), (13, 10), (3, 0), (3, 10), (0, 7), (0, 10)]
    assert s.all_finished()
    assert float(s.cost()[0]) == pytest.approx(6.0)


def test_replay_flags_invalid_actions() -> None:
    inst = random_instances(0, 2, 3, 10, 5, False)
    bad = torch.tensor([[0, 1, 2, 3, 0], [1, 1, 2, 3, 0]])  # depot first; stay at 1
    assert not replay(inst, bad).valid.any()


@pytest.mark.parametrize(
    "actions, message",
    [
        ([0, 1, 2, 0], "depot-to-depot"),
        ([1, 1, 0], "stays"),
        ([1, 0, 1, 0], "no demand left"),
        ([1, 0], "unserved"),
        ([1, 2, 0], "no split"),
        ([7, 0], "out of range"),
    ],
)
def test_validator_names_the_violation(actions: list[int], message: str) -> None:
    coords = np.array([[0, 0], [1, 0], [0, 1]], dtype=float)
    demand = np.array([0, 6, 6])
    with pytest.raises(InfeasibleSolution, match=message):
        check_solution(coords, demand, 10, actions, split=False)


def test_validator_sdvrp_allows_split() -> None:
    coords = np.array([[0, 0], [3, 4], [0, 1]], dtype=float)
    cost = check_solution(coords, np.array([0, 6, 6]), 10, [1, 2, 0, 2, 0], split=True, round_distances=True)
    # 0->1: 5, 1->2: sqrt(9+9)=4.24 -> 4, 2->0: 1, 0->2: 1, 2->0: 1
    assert cost == 12
