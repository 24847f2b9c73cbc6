"""CVRPLIB-like instances: Uchoa et al.'s recipe for the X set (Uchoa, Pecin, Pessoa, Poggi, Vidal &
Subramanian, "New benchmark instances for the capacitated vehicle routing problem", EJOR 2017).

Every instance draws, independently:

- the depot: central (500, 500), eccentric (0, 0) or random, on a 1000 x 1000 integer grid;
- the customers: random (uniform), clustered (3 to 8 seeds uniform on the grid; each customer
  around a seed drawn uniformly, at a distance with density proportional to r e^(-r/40), i.e.
  the recipe's attraction e^(-d/40) in the plane), or random-clustered (half each);
- the demands, one of the recipe's seven types: unitary; U[1, 10]; U[5, 10]; U[1, 100];
  U[50, 100]; quadrant-dependent (U[51, 100] in the first and third quadrants around the
  centre, U[1, 50] in the others); many small, few large (a share of 70-95 % U[1, 10], the
  rest U[50, 100]);
- the route size r from the triangular distribution on [3, 25] with mode 6 (our reading of the
  recipe's "long to very short routes"; `route_size="x"`), or uniform on [3, 25]
  (`route_size="uniform"`: long routes, r > 15, in 45 % of the instances instead of 24 %), or
  each of the two for half the instances (`route_size="mixed"`: long routes in 35 %), and the
  capacity Q = ceil(r * sum(d) / n); for the CVRP at least the largest demand (for the SDVRP a
  demand may exceed Q: it is split).

Coordinates are then normalised per instance exactly as a file's are at test time
(`FileInstance.normalised`: shifted to the minimum, divided by the largest side), so a model sees
training and test instances in the same frame. Demands stay integers (the env's exact units).
"""

from __future__ import annotations

import math

import torch

from common.config import ROUTE_SIZES
from common.vrp.env import Instances

GRID = 1000.0
DEPOTS = ("central", "eccentric", "random")
CUSTOMERS = ("random", "clustered", "random-clustered")
DEMANDS = ("unitary", "small-large-cv", "small-small-cv", "large-large-cv", "large-small-cv", "quadrant",
           "many-small-few-large")


def _triangular(low: float, mode: float, high: float, u: torch.Tensor) -> torch.Tensor:
    """Inverse CDF of the triangular distribution at uniforms `u`."""
    c = (mode - low) / (high - low)
    left = low + torch.sqrt(u * (high - low) * (mode - low))
    right = high - torch.sqrt((1 - u) * (high - low) * (high - mode))
    return torch.where(u < c, left, right)


def _depots(b: int, g: torch.Generator) -> torch.Tensor:
    kind = torch.randint(0, 3, (b,), generator=g)
    rand = torch.randint(0, int(GRID) + 1, (b, 2), generator=g).float()
    central = torch.full((b, 2), GRID / 2)
    return torch.where((kind == 0)[:, None], central, torch.where((kind == 1)[:, None], torch.zeros(b, 2), rand))


def _customers(b: int, n: int, g: torch.Generator) -> torch.Tensor:
    uniform = torch.randint(0, int(GRID) + 1, (b, n, 2), generator=g).float()
    seeds = torch.randint(0, int(GRID) + 1, (b, 8, 2), generator=g).float()
    count = torch.randint(3, 9, (b, 1), generator=g)  # 3..8 seeds per instance
    which = (torch.rand(b, n, generator=g) * count).long()  # a seed among the first `count`
    centre = torch.gather(seeds, 1, which[..., None].expand(b, n, 2))
    # radial density r e^(-r/40): a Gamma(2, 40) distance, the sum of two exponentials
    r = -40.0 * (torch.log(torch.rand(b, n, generator=g)) + torch.log(torch.rand(b, n, generator=g)))
    angle = torch.rand(b, n, generator=g) * (2 * math.pi)
    clustered = (centre + r[..., None] * torch.stack([angle.cos(), angle.sin()], -1)).round().clamp(0, GRID)
    kind = torch.randint(0, 3, (b, 1), generator=g)
    half = torch.arange(n)[None, :] < (n // 2)  # random-clustered: the first half clustered
    use_cluster = (kind == 1) | ((kind == 2) & half)
    return torch.where(use_cluster[..., None], clustered, uniform)


def _demands(xy: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    b, n, _ = xy.shape
    kind = torch.randint(0, len(DEMANDS), (b, 1), generator=g)

    def uniform(lo: int, hi: int) -> torch.Tensor:
        return torch.randint(lo, hi + 1, (b, n), generator=g).float()

    odd = ((xy[..., 0] >= GRID / 2) == (xy[..., 1] >= GRID / 2))  # first and third quadrants
    quadrant = torch.where(odd, uniform(51, 100), uniform(1, 50))
    share = 0.70 + 0.25 * torch.rand(b, 1, generator=g)
    many_small = torch.where(torch.rand(b, n, generator=g) < share, uniform(1, 10), uniform(50, 100))
    options = torch.stack([torch.ones(b, n), uniform(1, 10), uniform(5, 10), uniform(1, 100), uniform(50, 100),
                           quadrant, many_small], 0)  # [7, b, n]
    return torch.gather(options, 0, kind[None].expand(1, b, n))[0]


def generate_uchoa(n: int, batch_size: int, g: torch.Generator, split: bool, raw: bool = False,
                   route_size: str = "x") -> Instances:
    """`batch_size` instances of `n` customers by the X recipe (module doc), normalised per instance
    (`raw`: on the 1000 x 1000 grid, as a file would hold them); `route_size` one of ROUTE_SIZES."""
    if route_size not in ROUTE_SIZES:
        raise ValueError(f"route_size must be one of {ROUTE_SIZES}, got {route_size!r}")
    depot = _depots(batch_size, g)
    xy = torch.cat([depot[:, None], _customers(batch_size, n, g)], 1)  # [b, n + 1, 2] on the grid
    demand = torch.cat([torch.zeros(batch_size, 1), _demands(xy[:, 1:], g)], 1)
    u = torch.rand(batch_size, generator=g)
    r = _triangular(3.0, 6.0, 25.0, u) if route_size == "x" else 3.0 + 22.0 * u
    if route_size == "mixed":  # the coin is drawn last, so the other draws are those of x and uniform
        r = torch.where(torch.rand(batch_size, generator=g) < 0.5, _triangular(3.0, 6.0, 25.0, u), r)
    capacity = torch.ceil(r * demand.sum(1) / n)
    if not split:
        capacity = torch.maximum(capacity, demand.max(1).values)
    if raw:
        return Instances(xy, demand, capacity, split)
    lo = xy.min(1, keepdim=True).values
    span = (xy.max(1, keepdim=True).values - lo).amax(-1, keepdim=True).clamp(min=1.0)
    return Instances((xy - lo) / span, demand, capacity, split)
