"""Long hauls served by dedicated trips, outside the policy's routing (`problem.max_haul_km`).

The paper reports that long hauls (e.g. Hiroshima-Anjo) make training on the real supply chain
unstable. With a haul limit K, every customer farther than K from the depot is served by its own
out-and-back trips, ceil(demand / capacity) of them, each of length 2 d(depot, i), and is taken
out of the instance the policy routes: its demand becomes 0 and it moves onto the depot, so the
mask never offers it and the encoder sees no far-away point (indices stay the same, so the
policy's actions are actions of the original instance). The trips' length is the instance's
`fixed_cost`: every cost the env reports (sampled, baseline, validation, evaluation) is the whole
solution's, while the REINFORCE advantage is unchanged by it (a constant per instance).

Dedicated trips are a feasible but not optimal treatment of a far supplier: with split
deliveries a full-load shuttle is what an optimal solution does for the full loads, but the last
partial load could share a trip with suppliers on the way.
"""

from __future__ import annotations

import math
from dataclasses import replace

import torch
from torch import Tensor

from common.vrp.env import Instances


def far_customers(inst: Instances, max_haul: float) -> Tensor:
    """[B, N] bool: customers with demand farther than `max_haul` (locs units) from the depot."""
    d = (inst.locs - inst.locs[:, :1]).norm(dim=-1)
    far = (d > max_haul) & (inst.demand > 0)
    far[:, 0] = False
    return far


def take_out_long_hauls(inst: Instances, max_haul: float) -> Instances:
    """The instances the policy routes when customers beyond `max_haul` get dedicated trips."""
    far = far_customers(inst, max_haul)
    if not bool(far.any()):
        return inst
    d = (inst.locs - inst.locs[:, :1]).norm(dim=-1)
    trips = torch.ceil(inst.demand / inst.capacity[:, None]) * far
    fixed = (2 * d * trips).sum(-1)
    if inst.fixed_cost is not None:
        fixed = fixed + inst.fixed_cost
    locs = torch.where(far[..., None], inst.locs[:, :1].expand_as(inst.locs), inst.locs)
    demand = torch.where(far, torch.zeros_like(inst.demand), inst.demand)
    return replace(inst, locs=locs, demand=demand, fixed_cost=fixed)


def dedicated_trip_actions(far: Tensor, demand: Tensor, capacity: float) -> list[int]:
    """One instance's dedicated trips as actions ([i, 0] per trip), to append to the policy's
    actions: `far` [N] from `far_customers`, `demand` [N] the original demand."""
    out: list[int] = []
    for i in far.nonzero().flatten().tolist():
        out += [i, 0] * math.ceil(float(demand[i]) / capacity)
    return out
