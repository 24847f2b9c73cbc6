"""Batched SDVRP / CVRP environment in torch: one implementation, a `split` switch.

Conventions (docs/design.md, Conventions): node 0 is the depot, actions are node indices, the route starts and
ends at the depot. Demands are kept in integer units (as float tensors) so that deliveries are
exact; the model sees them divided by the capacity (capacity 1).

Split-delivery step: visiting node i delivers ``min(remaining_i, load_left)``; the load resets to
the full capacity at the depot. Feasible moves (the mask) exclude: the current node; nodes with
no remaining demand; every customer when the load is 0; the depot right after the depot unless
all demand is served; and for CVRP (no split) a customer whose demand exceeds the load left.

A fleet bound (`Instances.fleet`, vehicles per instance; None: unbounded, as in training) adds one
rule: a vehicle may go back to the depot before all demand is served only while the vehicles not
yet used can carry what is left (remaining total <= unused vehicles x capacity). For SDVRP that
keeps every episode within the fleet (the vehicle out can always deliver until it is empty); for
CVRP the rule is necessary, not sufficient (a bin-packing question): where it leaves no move at
all, the depot is allowed anyway and the episode uses more vehicles than the fleet, which the
caller counts (`VRPState.trips`). Every plan within the fleet stays reachable.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import torch
from torch import Tensor

MAX_ROTATIONS = 32
"""The most rotations `Instances.augment` takes (8 x 32 = 256 views of an instance)."""


def augment_views_ok(k: int) -> bool:
    """Whether `Instances.augment` takes k views: 1..8 symmetries, or 8 m with m = 2..MAX_ROTATIONS."""
    return 1 <= k <= 8 or (k % 8 == 0 and 2 <= k // 8 <= MAX_ROTATIONS)


@dataclass(frozen=True)
class Instances:
    """A batch of instances.

    locs:     [B, N, 2] coordinates (normalised for the model, N = n + 1 with the depot at 0)
    demand:   [B, N]    demand in integer units, 0 at the depot
    capacity: [B]       vehicle capacity in the same units
    split:    whether split deliveries are allowed (SDVRP) or not (CVRP)
    fixed_cost: [B] cost added to every route's length, or None: the dedicated trips of customers
              taken out of the policy's routing (see common/vrp/haul.py)
    fleet:    [B] vehicles available per instance, or None: unbounded (see the module's docstring)
    """

    locs: Tensor
    demand: Tensor
    capacity: Tensor
    split: bool
    fixed_cost: Tensor | None = None
    fleet: Tensor | None = None

    @property
    def batch_size(self) -> int:
        return self.locs.shape[0]

    @property
    def num_nodes(self) -> int:
        return self.locs.shape[1]

    @property
    def scaled_demand(self) -> Tensor:
        """[B, N] demand / capacity: what the model sees."""
        return self.demand / self.capacity[:, None]

    def _map(self, f: Callable[[Tensor], Tensor]) -> Instances:
        return replace(self, locs=f(self.locs), demand=f(self.demand), capacity=f(self.capacity),
                       fixed_cost=None if self.fixed_cost is None else f(self.fixed_cost),
                       fleet=None if self.fleet is None else f(self.fleet))

    def to(self, device: torch.device | str) -> Instances:
        return self._map(lambda t: t.to(device))

    def index(self, idx: Tensor | slice) -> Instances:
        return self._map(lambda t: t[idx])

    def repeat(self, k: int) -> Instances:
        """Each instance k times in a row (for best-of-k sampling): [B] -> [B * k]."""
        return self._map(lambda t: t.repeat_interleave(k, 0))

    def augment(self, k: int) -> Instances:
        """Each instance under k views of its coordinates, k in a row: [B] -> [B * k]. k in 1..8:
        the first k of the 8 symmetries of the unit square (identity first), isometries of
        [0, 1]^2, so a route has the same length on every copy (POMO's augmentation; Kwon et al.
        2020). k = 8 m (m = 2..MAX_ROTATIONS): the 8 symmetries under each of m rotations by
        j pi / (2 m), j = 0..m-1 (the first 8 copies the plain symmetries; the rotations as Kim et
        al.'s Sym-NCO, 2022, augment), each rotated copy shifted to its minimum and divided by its
        largest side, the frame of a normalised file: a similarity, so a route's length on a copy
        is the original's times the copy's scale and the best route over the copies is the same
        in either frame (`best_augmented` ranks them on the original).

        An instance in the anchored frame (its smallest x and smallest y exactly 0: a file or a
        uchoa instance normalised per instance, `FileInstance.normalised`) stays in it: each copy is
        shifted back to its minimum (a translation, lengths kept), so every copy is one the model
        could have been trained on; a reflection alone would put the points at the far side of
        the square. Other instances (uniform in the unit square, a preset's frame) are not moved
        by the 8 symmetries (a rotated copy is always normalised)."""
        if not augment_views_ok(k):
            raise ValueError(f"augmentation takes 1 to 8 symmetries or 8 m views (m = 2..{MAX_ROTATIONS} "
                             f"rotations), got {k}")
        sym = min(k, 8)
        rep = self.repeat(sym)
        x, y = rep.locs[..., 0], rep.locs[..., 1]
        views = [(x, y), (1 - x, y), (x, 1 - y), (1 - x, 1 - y), (y, x), (1 - y, x), (y, 1 - x), (1 - y, 1 - x)]
        which = torch.arange(rep.batch_size, device=x.device) % sym
        nx, ny = torch.zeros_like(x), torch.zeros_like(y)
        for v, (vx, vy) in enumerate(views[:sym]):
            pick = (which == v)[:, None]
            nx, ny = torch.where(pick, vx, nx), torch.where(pick, vy, ny)
        anchored = ((x.amin(1) == 0) & (y.amin(1) == 0))[:, None]
        nx = torch.where(anchored, nx - nx.amin(1, keepdim=True), nx)
        ny = torch.where(anchored, ny - ny.amin(1, keepdim=True), ny)
        sym_locs = torch.stack([nx, ny], -1)
        if k <= 8:
            return replace(rep, locs=sym_locs)
        m, b, n = k // 8, self.batch_size, self.num_nodes
        locs = sym_locs.view(b, 1, 8, n, 2).expand(b, m, 8, n, 2)
        theta = torch.arange(m, device=x.device, dtype=torch.float64) * (math.pi / 2 / m)
        cos, sin = theta.cos().to(x.dtype).view(1, m, 1, 1), theta.sin().to(x.dtype).view(1, m, 1, 1)
        rx = cos * locs[..., 0] - sin * locs[..., 1]
        ry = sin * locs[..., 0] + cos * locs[..., 1]
        rot = torch.stack([rx, ry], -1)
        lo = rot.amin(3, keepdim=True)
        span = (rot.amax(3, keepdim=True) - lo).amax(-1, keepdim=True).clamp(min=torch.finfo(x.dtype).tiny)
        rot = torch.cat([locs[:, :1], ((rot - lo) / span)[:, 1:]], 1)  # rotation 0: the symmetries as they are
        return replace(self.repeat(k), locs=rot.reshape(b * k, n, 2))

    def with_fixed(self, length: Tensor) -> Tensor:
        """Route lengths [B] plus the instances' fixed costs."""
        return length if self.fixed_cost is None else length + self.fixed_cost.to(length.dtype)


def as_sets(x: Instances | Sequence[Instances]) -> list[Instances]:
    """One batch, or several of different sizes (a set across sizes, `generate_sets`), as a list."""
    return [x] if isinstance(x, Instances) else list(x)


@dataclass(frozen=True)
class VRPState:
    """The state of a batch of episodes; `update` returns a new state.

    remaining: [B, N] demand still to collect (units); exactly 0 once served
    load_left: [B]    capacity left on the vehicle (units)
    current:   [B]    node the vehicle is at (long)
    length:    [B]    distance travelled so far (in `locs` units)
    steps:     number of actions taken
    trips:     [B]    vehicles used so far (routes started: moves from the depot to a customer)
    """

    inst: Instances
    remaining: Tensor
    load_left: Tensor
    current: Tensor
    length: Tensor
    steps: int
    trips: Tensor

    @staticmethod
    def initialize(inst: Instances) -> VRPState:
        b = inst.batch_size
        dev = inst.locs.device
        return VRPState(
            inst=inst,
            remaining=inst.demand.clone(),
            load_left=inst.capacity.clone(),
            current=torch.zeros(b, dtype=torch.long, device=dev),
            length=torch.zeros(b, dtype=inst.locs.dtype, device=dev),
            steps=0,
            trips=torch.zeros(b, dtype=torch.long, device=dev),
        )

    def update(self, action: Tensor) -> VRPState:
        """Take `action` [B] (node indices); returns the next state."""
        inst = self.inst
        idx = action[:, None]
        rem_sel = self.remaining.gather(1, idx).squeeze(1)
        delivered = torch.minimum(rem_sel, self.load_left)  # 0 at the depot
        remaining = self.remaining.scatter(1, idx, (rem_sel - delivered)[:, None])
        at_depot = action == 0
        load_left = torch.where(at_depot, inst.capacity, self.load_left - delivered)
        cur = inst.locs.gather(1, self.current[:, None, None].expand(-1, 1, 2)).squeeze(1)
        nxt = inst.locs.gather(1, idx[:, :, None].expand(-1, 1, 2)).squeeze(1)
        length = self.length + (nxt - cur).norm(dim=-1)
        trips = self.trips + ((self.current == 0) & ~at_depot).long()
        return VRPState(inst, remaining, load_left, action, length, self.steps + 1, trips)

    def all_served(self) -> Tensor:
        """[B] bool: no demand left anywhere."""
        return (self.remaining > 0).sum(-1) == 0

    def finished(self) -> Tensor:
        """[B] bool: all demand served and back at the depot."""
        return self.all_served() & (self.current == 0)

    def all_finished(self) -> bool:
        return bool(self.finished().all())

    def feasible(self) -> Tensor:
        """[B, N] bool mask of allowed next nodes (True = allowed)."""
        return feasible_mask(self.remaining, self.load_left, self.current, self.inst.split, self.fleet_room())

    def fleet_room(self) -> Tensor | None:
        """[B] what the vehicles not yet used can carry (units), or None without a fleet bound."""
        if self.inst.fleet is None:
            return None
        return (self.inst.fleet - self.trips).clamp(min=0) * self.inst.capacity

    def cost(self) -> Tensor:
        """[B] tour length plus the fixed cost; valid once finished (the return to the depot is an action)."""
        return self.inst.with_fixed(self.length)


def feasible_mask(remaining: Tensor, load_left: Tensor, current: Tensor, split: bool,
                  fleet_room: Tensor | None = None) -> Tensor:
    """Allowed next nodes for any leading shape: remaining [..., N], load_left [...], current [...];
    `fleet_room` [...]: what the unused vehicles can carry, under a fleet bound (module docstring)."""
    load = load_left[..., None]
    ok = (remaining > 0) & (load > 0)
    if not split:
        ok = ok & (remaining <= load)
    ok = ok.scatter(-1, current[..., None], False)
    all_served = (remaining > 0).sum(-1) == 0
    depot_ok = (current != 0) | all_served
    if fleet_room is not None:
        within = all_served | (remaining.sum(-1) <= fleet_room)
        stuck = ~ok[..., 1:].any(-1)  # no customer allowed: the depot anyway (beyond the fleet)
        depot_ok = depot_ok & (within | stuck)
    ok[..., 0] = depot_ok
    return ok


@dataclass(frozen=True)
class Trajectory:
    """What the decoder saw at every step of given routes, for teacher-forced evaluation.

    current:   [B, T]    node before step t (0 at t = 0)
    load_left: [B, T]    load before step t (units)
    remaining: [B, T, N] remaining demand before step t (units)
    feasible:  [B, T, N] mask before step t
    cost:      [B]       tour length of the routes plus the fixed cost
    valid:     [B]       whether every action was allowed and the episode finished
    """

    current: Tensor
    load_left: Tensor
    remaining: Tensor
    feasible: Tensor
    cost: Tensor
    valid: Tensor

    def to(self, device: torch.device | str) -> Trajectory:
        return Trajectory(*(t.to(device) for t in (self.current, self.load_left, self.remaining, self.feasible,
                                                    self.cost, self.valid)))


def replay(inst: Instances, actions: Tensor) -> Trajectory:
    """Replay action sequences [B, T] through the env, recording every step's decoder inputs."""
    state = VRPState.initialize(inst)
    cur, load, rem, feas = [], [], [], []
    valid = torch.ones(inst.batch_size, dtype=torch.bool, device=actions.device)
    for t in range(actions.shape[1]):
        mask = state.feasible()
        a = actions[:, t]
        valid &= mask.gather(1, a[:, None]).squeeze(1)
        cur.append(state.current)
        load.append(state.load_left)
        rem.append(state.remaining)
        feas.append(mask)
        state = state.update(a)
    valid &= state.finished()
    return Trajectory(
        current=torch.stack(cur, 1),
        load_left=torch.stack(load, 1),
        remaining=torch.stack(rem, 1),
        feasible=torch.stack(feas, 1),
        cost=state.cost(),
        valid=valid,
    )


def tour_length(locs: Tensor, actions: Tensor) -> Tensor:
    """[B] length of depot -> actions... -> depot (padding zeros cost nothing)."""
    b = locs.shape[0]
    zero = torch.zeros(b, 1, dtype=actions.dtype, device=actions.device)
    seq = torch.cat([zero, actions, zero], 1)
    pts = locs.gather(1, seq[:, :, None].expand(-1, -1, 2))
    return (pts[:, 1:] - pts[:, :-1]).norm(dim=-1).sum(-1)


def max_steps(inst: Instances) -> int:
    """An upper bound on episode length: each customer visit finishes a customer or empties the
    vehicle (at most ceil(total / capacity) times), and depot visits alternate with them."""
    total = (inst.demand.sum(-1) / inst.capacity).max().item()
    return int(2 * (inst.num_nodes - 1 + math.ceil(total)) + 2)
