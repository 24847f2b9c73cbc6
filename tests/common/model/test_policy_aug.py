"""Augmented decoding: the 8 symmetries of the unit square keep every route's length; the best over
them is never worse than plain greedy, and one symmetry is plain greedy; rotated views are
similarities of the instance in its frame, and the best over them contains the 8 symmetries';
multi-start decoding contains the augmented greedy routes and forces each first stop."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from common.model.policy import AttentionModel, best_augmented, best_multistart
from common.vrp import generate
from common.vrp.env import replay, tour_length
from tests.helpers import small_config


def test_symmetries_keep_lengths_and_the_best_is_no_worse_than_greedy() -> None:
    cfg = small_config("kool-cvrp20")
    torch.manual_seed(0)
    policy = AttentionModel(cfg).eval()
    inst = generate(cfg.problem, 12, 5)
    aug = inst.augment(8)
    assert aug.batch_size == 96 and torch.equal(aug.demand, inst.demand.repeat_interleave(8, 0))
    assert float(aug.locs.min()) >= 0.0 and float(aug.locs.max()) <= 1.0
    assert torch.equal(aug.locs[::8], inst.locs)  # the identity first
    assert len({tuple(aug.locs[k, 1].tolist()) for k in range(8)}) == 8  # eight different views
    with torch.no_grad():
        greedy = policy.decode(inst, "greedy")
        # one route on all eight copies: one length
        lengths = tour_length(aug.locs, greedy.actions.repeat_interleave(8, 0)).view(12, 8)
        assert torch.allclose(lengths, lengths[:, :1].expand(-1, 8), atol=1e-5)
        one = best_augmented(policy, inst, 1)
        best = best_augmented(policy, inst, 8)
    assert torch.equal(one.actions, greedy.actions) and torch.allclose(one.cost, greedy.cost)
    assert bool((best.cost <= greedy.cost + 1e-6).all())
    assert torch.allclose(replay(inst, best.actions).cost, best.cost, atol=1e-5)  # the route on the original


def test_an_anchored_instance_keeps_its_frame_on_every_copy() -> None:
    """A normalised instance (smallest x and y 0, as files and uchoa instances are): every copy is
    anchored at 0 too, with the same distances; a unit-square instance is reflected as it is."""
    cfg = small_config("general-cvrp")
    inst = generate(cfg.problem, 6, 3, n=30)
    assert bool((inst.locs.amin(1) == 0).all())
    aug = inst.augment(8)
    assert bool((aug.locs.amin(1) == 0).all()) and float(aug.locs.max()) <= 1.0
    d = torch.cdist(aug.locs.double(), aug.locs.double()).view(6, 8, 31, 31)
    assert torch.allclose(d, d[:, :1].expand_as(d), atol=1e-6)
    # the copies are the plain symmetries, translated: (1 - x, y) shifted back by min(1 - x) = 1 - max(x)
    x, y = inst.locs[0, :, 0], inst.locs[0, :, 1]
    assert torch.allclose(aug.locs[1, :, 0], x.max() - x) and torch.allclose(aug.locs[1, :, 1], y)
    plain = generate(small_config("kool-cvrp20").problem, 4, 5)  # unit square, not anchored: unmoved
    aug = plain.augment(8)
    assert torch.allclose(aug.locs[1::8, :, 0], 1 - plain.locs[:, :, 0])


def test_multistart_forces_each_first_stop_and_is_no_worse_than_augmented_greedy() -> None:
    """`first` forces the first node (a mask-forbidden one is left to the mode); every greedy
    route starts at some customer, so the best over every start on each symmetry contains
    greedy-aug's routes: never worse, chunked or not, and its cost is its route's replayed length."""
    cfg = small_config("general-cvrp")
    torch.manual_seed(1)
    policy = AttentionModel(cfg).eval()
    inst = generate(cfg.problem, 5, 7, n=15)
    with torch.no_grad():
        first = torch.tensor([3, 1, 15, 7, 9])
        forced = policy.decode(inst, "greedy", first=first)
        assert torch.equal(forced.actions[:, 0], first)
        aug = best_augmented(policy, inst, 8)
        multi = best_multistart(policy, inst, 8)
        chunked = best_multistart(policy, inst, 8, chunk=40 * 3)  # 3 starts per chunk
        plain = best_multistart(policy, inst, 1)
    assert bool((multi.cost <= aug.cost + 1e-6).all()) and bool((multi.cost < aug.cost - 1e-6).any())
    assert torch.allclose(chunked.cost, multi.cost) and bool((multi.cost <= plain.cost + 1e-6).all())
    assert torch.allclose(replay(inst, multi.actions).cost, multi.cost, atol=1e-5)
    assert bool(replay(inst, multi.actions).valid.all())


def test_rotated_views_are_similarities_in_the_files_frame() -> None:
    """augment(8 m): per instance the 8 symmetries first (exactly augment(8)'s), then each of them
    rotated by j pi / (2 m); every copy anchored at 0 with its largest side 1 (a normalised
    file's frame) and its distances the original's times one scale; all 8 m views differ. A
    rotated copy against an independent rotation in numpy; 12 and 8 x 33 views are refused."""
    cfg = small_config("general-cvrp")
    inst = generate(cfg.problem, 3, 11, n=25)
    m = 3
    aug = inst.augment(8 * m)
    assert aug.batch_size == 3 * 24 and torch.equal(aug.demand, inst.demand.repeat_interleave(24, 0))
    view = aug.locs.view(3, m, 8, 26, 2)
    assert torch.equal(view[:, 0].reshape(24, 26, 2), inst.augment(8).locs)
    assert bool((aug.locs.amin(1) == 0).all())
    side = (aug.locs.amax(1) - aug.locs.amin(1)).amax(-1)
    assert torch.allclose(side, torch.ones_like(side), atol=1e-6)
    d0 = torch.cdist(inst.locs.double(), inst.locs.double())  # [3, 26, 26]
    d = torch.cdist(aug.locs.double(), aug.locs.double()).view(3, 24, 26, 26)
    scale = d[..., 0, 1:].sum(-1) / d0[:, None, 0, 1:].sum(-1)  # [3, 24]
    assert torch.allclose(d, scale[..., None, None] * d0[:, None], atol=1e-5)
    for b in range(3):
        assert len({tuple(np.round(aug.locs[b * 24 + c].numpy(), 4).ravel()) for c in range(24)}) == 24
    # copy 8 of instance 0: the identity symmetry rotated by pi / 6
    xy = inst.locs[0].double().numpy()
    t = math.pi / 2 / m
    rot = xy @ np.array([[math.cos(t), math.sin(t)], [-math.sin(t), math.cos(t)]])
    rot = rot - rot.min(0)
    rot = rot / (rot.max(0)).max()
    assert np.allclose(aug.locs[8].double().numpy(), rot, atol=1e-5)
    for bad in (12, 8 * 33, 0):
        with pytest.raises(ValueError, match="augmentation takes"):
            inst.augment(bad)


def test_the_best_over_rotated_views_contains_the_symmetries_and_is_costed_on_the_original() -> None:
    cfg = small_config("general-cvrp")
    torch.manual_seed(2)
    policy = AttentionModel(cfg).eval()
    inst = generate(cfg.problem, 6, 13, n=20)
    with torch.no_grad():
        eight = best_augmented(policy, inst, 8)
        more = best_augmented(policy, inst, 32)
    # the same route on a symmetry's copy and on the original: lengths equal up to float rounding
    assert bool((more.cost <= eight.cost + 1e-5).all()) and bool((more.cost < eight.cost - 1e-3).any())
    trajectory = replay(inst, more.actions)
    assert bool(trajectory.valid.all()) and torch.allclose(trajectory.cost, more.cost, atol=1e-5)
    with pytest.raises(ValueError, match="at most the 8 symmetries"):
        best_augmented(policy, inst, 16, samples=2)
