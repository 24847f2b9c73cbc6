"""Seeded instance generators for the presets' distributions."""

from __future__ import annotations

import hashlib

import torch

from common.config import ProblemConfig
from common.vrp.env import Instances


def stream_seed(base: int, *parts: int) -> int:
    """A 63-bit seed for (base, epoch, batch, ...): the same data stream on every run and resume."""
    h = hashlib.sha256(repr((base, *parts)).encode()).digest()
    return int.from_bytes(h[:8], "little") & ((1 << 63) - 1)


def generate(problem: ProblemConfig, batch_size: int, seed: int, device: str | torch.device = "cpu") -> Instances:
    """`batch_size` instances of `problem`'s distribution, reproducibly from `seed`.

    uniform: depot and customers uniform in the unit square; demand integers uniform in
    [demand_low, demand_high]; capacity `capacity` units.
    """
    g = torch.Generator().manual_seed(seed)
    n = problem.num_customers
    locs = torch.rand(batch_size, n + 1, 2, generator=g)
    demand = torch.randint(problem.demand_low, problem.demand_high + 1, (batch_size, n + 1), generator=g)
    demand[:, 0] = 0
    capacity = torch.full((batch_size,), float(problem.capacity))
    return Instances(locs, demand.float(), capacity, problem.split).to(device)
