"""Tiny instances solved by brute force: the env agrees and no policy beats the optimum."""

from __future__ import annotations

import pytest
import torch

from common.model.policy import AttentionModel
from common.vrp import Instances, VRPState, routes_to_actions
from tests.helpers import cvrp_optimum, sdvrp_optimum, small_config, tiny


@pytest.mark.parametrize("seed", range(4))
def test_cvrp_policy_never_beats_brute_force(seed: int) -> None:
    c, d = tiny(seed, 6, 10, 6)
    opt, routes = cvrp_optimum(c, d, 10)
    inst = Instances(torch.tensor(c, dtype=torch.float64)[None], torch.tensor(d, dtype=torch.float64)[None],
                     torch.tensor([10.0], dtype=torch.float64), False)
    s = VRPState.initialize(inst)
    for a in routes_to_actions(routes):
        assert bool(s.feasible()[0, a])
        s = s.update(torch.tensor([a]))
    assert s.all_finished()
    assert float(s.cost()[0]) == pytest.approx(opt, abs=1e-9)
    torch.manual_seed(seed)
    policy = AttentionModel(small_config("kool-cvrp20")).double().eval()
    rep = inst.repeat(64)
    with torch.no_grad():
        out = policy.decode(rep, "sample", torch.Generator().manual_seed(seed))
    assert (out.cost >= opt - 1e-9).all()
    assert float(out.cost.min()) >= opt - 1e-9


@pytest.mark.parametrize("seed", range(3))
def test_sdvrp_policy_never_beats_brute_force(seed: int) -> None:
    c, d = tiny(seed, 4, 10, 14)
    opt = sdvrp_optimum(c, d, 10)
    inst = Instances(torch.tensor(c, dtype=torch.float64)[None], torch.tensor(d, dtype=torch.float64)[None],
                     torch.tensor([10.0], dtype=torch.float64), True)
    torch.manual_seed(seed)
    policy = AttentionModel(small_config("kool-sdvrp20")).double().eval()
    with torch.no_grad():
        out = policy.decode(inst.repeat(128), "sample", torch.Generator().manual_seed(seed))
    assert (out.cost >= opt - 1e-9).all()


def test_split_brute_force_matches_cvrp_when_no_split_helps() -> None:
    """With every demand <= capacity and total <= capacity, both optima are the single-trip TSP."""
    c, d = tiny(7, 4, 100, 5)
    assert sdvrp_optimum(c, d, 100) == pytest.approx(cvrp_optimum(c, d, 100)[0])
