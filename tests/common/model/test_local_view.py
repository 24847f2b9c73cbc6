"""The decoder's local view (model.local_k): the k nearest feasible nodes a plain loop finds, their
features the same at any scale and position of the instance, and decoding and teacher forcing in
agreement with it on."""

from __future__ import annotations

import math

import pytest
import torch

from common.model.policy import AttentionModel
from common.vrp import generate, replay
from common.vrp.env import Instances, VRPState
from tests.helpers import small_config


def _double(inst: Instances, scale: float = 1.0, shift: float = 0.0) -> Instances:
    return type(inst)(inst.locs.double() * scale + shift, inst.demand.double(), inst.capacity.double(), inst.split)


def _model(preset: str, k: int, seed: int = 0, bias: str = "none") -> AttentionModel:
    cfg = small_config(preset)
    cfg.model.local_k, cfg.model.distance_bias = k, bias
    cfg.model.ff_dropout = 0.0  # dropout draws a new mask per encoder pass
    torch.manual_seed(seed)
    return AttentionModel(cfg.validate()).double()


def _states(inst: Instances, steps: int) -> list[VRPState]:
    """The states along a fixed sequence of nearest-feasible moves (a walk through the env)."""
    state, out = VRPState.initialize(inst), []
    for _ in range(steps):
        out.append(state)
        feas = state.feasible()
        state = state.update(torch.where(feas[:, 1:].any(1), feas[:, 1:].float().argmax(1) + 1, 0))
    return out


@pytest.mark.parametrize("k", [1, 4, 30])
def test_the_local_logits_equal_a_loop_over_the_nearest_feasible_nodes(k: int) -> None:
    policy = _model("kool-sdvrp20", k, seed=1)
    assert policy.local is not None
    inst = _double(generate(small_config("kool-sdvrp20").problem, 3, 2))
    cap = inst.capacity[:, None]
    pair_d = torch.cdist(inst.locs, inst.locs)
    for state in _states(inst, 6):
        feas = state.feasible()
        load, rem = state.load_left[:, None] / cap, (state.remaining / cap)[:, None]
        got = policy.local(pair_d, inst.locs, state.current[:, None], load, rem, feas[:, None])[:, 0]
        for b in range(inst.batch_size):
            c = int(state.current[b])
            near = sorted((math.dist(inst.locs[b, c].tolist(), inst.locs[b, j].tolist()), j)
                          for j in range(inst.num_nodes) if feas[b, j])[:k]
            radius = max(max(d for d, _ in near), 1e-9)
            want = torch.zeros(inst.num_nodes, dtype=torch.float64)
            for d, j in near:
                dx, dy = ((inst.locs[b, j] - inst.locs[b, c]) / radius).tolist()
                x = torch.tensor([dx, dy, d / radius, float(rem[b, 0, j]), float(j == 0), float(load[b, 0])],
                                 dtype=torch.float64)
                want[j] = policy.local.mlp(x)[0]
            assert torch.allclose(got[b], want, atol=1e-10), (k, b)


def test_the_local_view_is_the_same_at_any_scale_and_position() -> None:
    """Coordinates scaled by 3 and shifted: the same neighbours, the same features, the same logits."""
    policy = _model("kool-cvrp20", 5, seed=2)
    assert policy.local is not None
    base = generate(small_config("kool-cvrp20").problem, 4, 3)
    a, b = _double(base), _double(base, scale=3.0, shift=-0.7)
    cap = a.capacity[:, None]
    for state in _states(a, 5):
        args = (state.current[:, None], state.load_left[:, None] / cap, (state.remaining / cap)[:, None],
                state.feasible()[:, None])
        ia, fa, _ = policy.local.neighbours(torch.cdist(a.locs, a.locs), a.locs, *args)
        ib, fb, _ = policy.local.neighbours(torch.cdist(b.locs, b.locs), b.locs, *args)
        assert torch.equal(ia, ib) and torch.allclose(fa, fb, atol=1e-9)


@pytest.mark.parametrize("preset,bias", [("kool-cvrp20", "none"), ("kool-sdvrp20", "icam"), ("paper", "none")])
def test_teacher_forcing_equals_decoding_with_the_local_view(preset: str, bias: str) -> None:
    policy = _model(preset, 4, seed=3, bias=bias)
    inst = _double(generate(small_config(preset).problem, 12, 4))
    with torch.no_grad():
        out = policy.decode(inst, "sample", torch.Generator().manual_seed(2))
    ll = policy.evaluate(inst, out.actions)
    assert replay(inst, out.actions).valid.all()
    assert torch.allclose(out.log_likelihood, ll.detach(), atol=1e-9)
    ll.sum().backward()
    grads = [p.grad for n, p in policy.named_parameters() if n.startswith("local.")]
    assert grads and all(g is not None and torch.isfinite(g).all() for g in grads)
    assert sum(float(g.abs().sum()) for g in grads if g is not None) > 0


def test_off_adds_no_parameter() -> None:
    assert not [n for n, _ in _model("kool-cvrp20", 0).named_parameters() if n.startswith("local.")]
