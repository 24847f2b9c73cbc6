"""VRPLIB instance files (read with `vrplib`) and VRPLIB `.sol` solutions.

Costs are reported in the file's own units and rounding convention (CVRPLIB and DIMACS: each
edge's Euclidean length rounded to the nearest integer); the model sees coordinates normalised
into the unit square.
"""

from __future__ import annotations

import math
import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import vrplib

from common.errors import InstanceError
from common.process import file_mode
from common.vrp.env import Instances
from common.vrp.solution import actions_to_routes, check_solution

# What an instance file may hold, checked before any cast (a hostile file gets a one-line
# InstanceError, never a hang, an overflow or a `.sol` that leaves a customer out):
MAX_NODES = 5001
"""Nodes (depot included): the encoder's attention is quadratic in the node count."""
MAX_QUANTITY = 2**24
"""Demands and capacity: the env holds them in float32, exact for integers up to 2^24."""
MAX_COORD = 1e9
"""|coordinate|: squared distances stay exact enough in float64, normalising stays finite."""
MAX_LOADS_PER_CUSTOMER = 16
"""SDVRP: the vehicle loads the demands need (sum of ceil(demand / capacity)) per customer, on
average: every load is at least one decode step, so this bounds the decode's length."""


@dataclass
class FileInstance:
    """One instance in its file's units. Node 0 is the depot (the file's node 1)."""

    name: str
    coords: np.ndarray  # [N, 2]
    demand: np.ndarray  # [N] integer units, 0 at the depot
    capacity: int
    split: bool
    round_distances: bool = True
    path: Path | None = None
    frame: tuple[np.ndarray, float] | None = None  # fixed (offset, span) of the model's frame, e.g. a preset's
    unmodelled: tuple[str, ...] = ()  # constraints the file states that the env does not model (DISTANCE, ...)
    fleet: int | None = None  # the vehicles the file states (VEHICLES, or the classic sets' COMMENT); None: unbounded

    @property
    def num_customers(self) -> int:
        return len(self.demand) - 1

    def normalised(self) -> tuple[np.ndarray, float]:
        """Coordinates shifted and scaled into the unit square (aspect kept), and the scale; in
        `frame` when one is set (instances drawn from a preset keep the preset's frame)."""
        if self.frame is not None:
            lo, span = self.frame
            return (self.coords - lo) / span, span
        lo = self.coords.min(0)
        span = float((self.coords.max(0) - lo).max()) or 1.0
        return (self.coords - lo) / span, span

    def to_instances(self, fleet: int | None = None) -> Instances:
        """The instance for the model; `fleet` vehicles at most (None: unbounded; the env's rule)."""
        locs, _ = self.normalised()
        return Instances(
            locs=torch.tensor(locs, dtype=torch.float32)[None],
            demand=torch.tensor(self.demand, dtype=torch.float32)[None],
            capacity=torch.tensor([float(self.capacity)]),
            split=self.split,
            fleet=None if fleet is None else torch.tensor([float(fleet)]),
        )

    def cost(self, actions: list[int]) -> float:
        """Validated cost of an action sequence, in the file's units and rounding."""
        return check_solution(self.coords, self.demand, self.capacity, actions, self.split,
                              self.round_distances)


def read_instance(path: str | Path, split: bool | None = None, round_distances: bool | None = None,
                  allow_unmodelled: bool = False) -> FileInstance:
    """Read a VRPLIB file; `split` defaults to TYPE == SDVRP. Raises InstanceError on bad files and
    on files stating constraints the env does not model (a route-length limit, service times, time
    windows), unless `allow_unmodelled` (the instance then records them). A fleet size (VEHICLES,
    or the classic sets' COMMENT) is recorded as `fleet` (`fleet_size`)."""
    path = Path(path)
    data = _parse(path)
    kind = str(data.get("type", "CVRP")).upper()
    is_split = kind == "SDVRP" if split is None else split
    ewt = _check_sections(path, data)
    coords, demand = _arrays(path, data)
    capacity = _capacity(path, data, demand, is_split)
    rounding = (ewt == "EUC_2D") if round_distances is None else round_distances
    unmodelled = unmodelled_constraints(data)
    if unmodelled and not allow_unmodelled:
        raise InstanceError(f"{path}: states {' and '.join(unmodelled)}, which qroute does not model (its routes "
                            "could break them); --ignore-unmodelled routes it anyway")
    return FileInstance(str(data.get("name", path.stem)), coords, demand.astype(np.int64), int(capacity), is_split,
                        rounding, path, unmodelled=unmodelled, fleet=fleet_size(path, data))


# VRPLIB fields that constrain routes beyond capacity, which the env does not model
UNMODELLED = {"distance": "DISTANCE (a route-length limit)", "service_time": "SERVICE_TIME (time at each customer)",
              "time_window": "TIME_WINDOW_SECTION"}

# Augerat et al.'s A/B/P and Christofides and Eilon's E state the fleet in the comment only
# ("No of trucks: 5", "Min no of trucks: 3"); their optimal solutions use exactly that many.
_TRUCKS = re.compile(r"\bno\.? of trucks\s*:\s*(\d+)", re.IGNORECASE)


def fleet_size(path: Path, data: dict) -> int | None:
    """The vehicles a parsed VRPLIB file states: its VEHICLES field, else a COMMENT's "No of
    trucks: K" (the classic sets' convention); None when it states none (an unbounded fleet)."""
    value = data.get("vehicles")
    if value is not None:
        try:
            k = float(value)
        except (TypeError, ValueError):
            raise InstanceError(f"{path}: VEHICLES is not a number") from None
        if not math.isfinite(k) or k < 1 or k != round(k):
            raise InstanceError(f"{path}: VEHICLES must be a positive integer, got {value}")
        return int(k)
    found = _TRUCKS.search(str(data.get("comment", "")))
    return int(found.group(1)) if found and int(found.group(1)) >= 1 else None


def unmodelled_constraints(data: dict) -> tuple[str, ...]:
    """The constraints a parsed VRPLIB file states that qroute's routes ignore (a zero DISTANCE or
    SERVICE_TIME states none)."""
    out = []
    for key, what in UNMODELLED.items():
        value = data.get(key)
        if value is None:
            continue
        if key in ("distance", "service_time") and np.all(np.asarray(value, dtype=float) == 0):
            continue
        out.append(what)
    return tuple(out)


def _parse(path: Path) -> dict:
    if not path.is_file():
        raise InstanceError(f"{path}: no such instance file")
    try:
        return vrplib.read_instance(path, compute_edge_weights=False)
    except Exception as exc:  # vrplib raises many kinds on malformed text
        raise InstanceError(f"{path}: cannot parse VRPLIB instance ({type(exc).__name__}: {exc})") from None


def _check_sections(path: Path, data: dict) -> str:
    """The edge weight type (2-D coordinates only) after checking that every section is there."""
    ewt = str(data.get("edge_weight_type", "EUC_2D")).upper()
    if ewt not in ("EUC_2D", "EXACT_2D", "FLOAT_2D"):
        raise InstanceError(f"{path}: EDGE_WEIGHT_TYPE {ewt} not supported (the policy needs 2-D coordinates)")
    for key in ("node_coord", "demand", "capacity"):
        if key not in data:
            raise InstanceError(f"{path}: missing {key.upper()} section")
    if "depot" not in data or len(np.atleast_1d(data["depot"])) == 0:
        raise InstanceError(f"{path}: missing DEPOT_SECTION")
    return ewt


def _first_failure(path: Path, checks: list[tuple[bool, str]]) -> None:
    for ok, what in checks:
        if not ok:
            raise InstanceError(f"{path}: {what}")


def _integer(path: Path, name: str, value: object, lo: float, hi: float) -> int:
    """A scalar field of the file as an integer in [lo, hi], or a one-line InstanceError."""
    try:
        x = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError, OverflowError):
        raise InstanceError(f"{path}: {name} {value!r} is not a number") from None
    if not math.isfinite(x) or x != round(x):
        raise InstanceError(f"{path}: {name} {value} is not an integer")
    if not lo <= x <= hi:
        raise InstanceError(f"{path}: {name} {value} is outside the supported {lo:g}..{hi:g}")
    return int(x)


def _array(path: Path, name: str, value: object) -> np.ndarray:
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError, OverflowError):
        raise InstanceError(f"{path}: {name} is not a table of numbers") from None


def _arrays(path: Path, data: dict) -> tuple[np.ndarray, np.ndarray]:
    coords = _array(path, "NODE_COORD_SECTION", data["node_coord"])
    demand = _array(path, "DEMAND_SECTION", data["demand"]).reshape(-1)
    depots = _array(path, "DEPOT_SECTION", data["depot"]).reshape(-1)
    dim = _integer(path, "DIMENSION", data.get("dimension", len(coords)), 2, MAX_NODES)
    _first_failure(path, [
        (coords.ndim == 2 and coords.shape[1] == 2, "NODE_COORD_SECTION must have two coordinates per node"),
        (len(coords) == dim and len(demand) == dim,
         f"DIMENSION is {dim} but there are {len(coords)} coordinates and {len(demand)} demands"),
        (len(depots) == 1 and depots[0] == 0, "exactly one depot, node 1, is supported "
         f"(got {', '.join(f'{d + 1:g}' for d in depots) or 'none'})"),
    ])
    _first_failure(path, [
        (bool(np.all(np.isfinite(coords))), "non-finite coordinates"),
        (bool(np.all(np.abs(coords) <= MAX_COORD)), f"a coordinate beyond the supported +-{MAX_COORD:g}"),
        (bool(np.all(np.isfinite(demand))), "NaN or infinite demand"),
    ])
    _first_failure(path, [
        (not np.any(demand < 0), f"negative demand at node {int(np.argmax(demand < 0)) + 1}"),
        (bool(np.all(demand == np.round(demand))), "demands must be integers"),
        (not np.any(demand > MAX_QUANTITY), f"demand {demand.max():g} at node {int(demand.argmax()) + 1} exceeds "
                                            f"the supported 2^24 = {MAX_QUANTITY}"),
        (demand[0] == 0, f"the depot has demand {demand[0]:g}, expected 0"),
    ])
    return coords, demand


def _capacity(path: Path, data: dict, demand: np.ndarray, is_split: bool) -> float:
    capacity = _integer(path, "CAPACITY", data["capacity"], 1, MAX_QUANTITY)
    if not is_split and demand.max() > capacity:
        raise InstanceError(
            f"{path}: CVRP demand {demand.max():g} at node {int(demand.argmax()) + 1} exceeds capacity {capacity:g}"
        )
    if len(demand) < 2 or demand[1:].sum() == 0:
        raise InstanceError(f"{path}: no customer demand")
    loads = float(np.ceil(demand[1:] / capacity).sum())
    if loads > MAX_LOADS_PER_CUSTOMER * (len(demand) - 1):
        raise InstanceError(f"{path}: the demands need {loads:.0f} vehicle loads of capacity {capacity}, more than "
                            f"the supported {MAX_LOADS_PER_CUSTOMER} per customer")
    return float(capacity)


def write_solution(path: str | Path, actions: list[int], cost: float, extra: dict | None = None) -> Path:
    """Write a VRPLIB `.sol` (customers numbered as in CVRPLIB's files: file node id minus one).

    Written to a temporary file and renamed, so an existing file is never left half-written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    routes = actions_to_routes(actions)
    data: dict = {"Cost": _fmt_cost(cost)}
    data.update(extra or {})
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        vrplib.write_solution(tmp, routes, data)
        os.chmod(tmp, file_mode())  # as any other file the user writes (mkstemp gives 0o600)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def read_solution(path: str | Path) -> tuple[list[list[int]], float | None]:
    """Routes (internal customer indices) and the stated cost of a `.sol` file."""
    try:
        sol = vrplib.read_solution(path)
    except Exception as exc:
        raise InstanceError(f"{path}: cannot parse solution ({type(exc).__name__}: {exc})") from None
    cost = sol.get("cost")
    return [list(map(int, r)) for r in sol["routes"]], (float(cost) if cost is not None else None)


def _fmt_cost(cost: float) -> int | float:
    return int(cost) if float(cost).is_integer() else round(float(cost), 6)
