"""Tiny instances solved by brute force: the env agrees and no policy beats the optimum."""

from __future__ import annotations

import itertools
import math
from functools import cache

import numpy as np
import pytest
import torch

from common.model.policy import AttentionModel
from common.vrp import Instances, VRPState, routes_to_actions
from tests.helpers import small_config


def partitions(items: list[int]):
    if not items:
        yield []
        return
    first, rest = items[0], items[1:]
    for p in partitions(rest):
        for i in range(len(p)):
            yield p[:i] + [[first, *p[i]]] + p[i + 1:]
        yield [[first], *p]


def dist(c: np.ndarray, a: int, b: int) -> float:
    return math.hypot(*(c[a] - c[b]))


def cvrp_optimum(c: np.ndarray, demand: np.ndarray, cap: int) -> tuple[float, list[list[int]]]:
    """Set partitions into capacity-feasible trips, each trip's best order by permutations."""
    @cache
    def trip(cs: frozenset) -> tuple[float, tuple[int, ...]]:
        best = (math.inf, ())
        for perm in itertools.permutations(sorted(cs)):
            seq = (0, *perm, 0)
            cost = sum(dist(c, a, b) for a, b in zip(seq, seq[1:]))
            best = min(best, (cost, perm))
        return best

    best = (math.inf, [])
    for part in partitions(list(range(1, len(demand)))):
        if any(sum(demand[i] for i in r) > cap for r in part):
            continue
        trips = [trip(frozenset(r)) for r in part]
        total = sum(t[0] for t in trips)
        if total < best[0]:
            best = (total, [list(t[1]) for t in trips])
    return best


def sdvrp_optimum(c: np.ndarray, demand: np.ndarray, cap: int) -> float:
    """Shortest action sequence cost over the env's action space (deliver min(remaining, load))."""
    n = len(demand)

    @cache
    def go(cur: int, rem: tuple[int, ...], load: int) -> float:
        if sum(rem) == 0:
            return dist(c, cur, 0)
        best = math.inf
        if cur != 0:
            best = dist(c, cur, 0) + go(0, rem, cap)
        if load > 0:
            for a in range(1, n):
                if a != cur and rem[a] > 0:
                    d = min(rem[a], load)
                    r = list(rem)
                    r[a] -= d
                    best = min(best, dist(c, cur, a) + go(a, tuple(r), load - d))
        return best

    return go(0, tuple(int(x) for x in demand), cap)


def tiny(seed: int, n: int, cap: int, hi: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    c = rng.random((n + 1, 2))
    d = rng.integers(1, hi + 1, n + 1)
    d[0] = 0
    return c, d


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
