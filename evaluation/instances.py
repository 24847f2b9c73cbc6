"""Instances to route: VRPLIB files and folders, a preset's draw, the CVRPLIB and DIMACS suites, their
reference costs and fleet sizes."""

from __future__ import annotations

import csv
import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from common import data_path
from common.config import PRESETS, load_config
from common.errors import ConfigError, InstanceError
from common.vrp import stream_seed
from common.vrp.files import FileInstance, read_instance, read_solution
from common.vrp.generate import generate_sets, km_per_unit
from common.vrp.solution import check_solution, routes_to_actions
from common.wire.protocol import Stream

log = logging.getLogger(__name__)

DATA = data_path("instances")  # shipped with the package (common/data/README.md)
SUITES = {
    "cvrplib": [("CVRP", name) for name in ("A", "B", "E", "P", "X", "XML100")],
    "dimacs-sdvrp": [("SDVRP", name) for name in ("SET-1", "SET-2", "SET-4")],
}


def parse_fleet(text: str) -> str | int | None:
    """`file` (each file's stated fleet), `none` (unbounded) or a positive integer K."""
    if text in ("file", "none"):
        return None if text == "none" else "file"
    try:
        k = int(text)
    except ValueError:
        k = 0
    if k < 1:
        raise ConfigError(f"--fleet must be file, none or a positive integer, got {text!r}")
    return k


def fleet_for(fi: FileInstance, fleet: str | int | None) -> int | None:
    """An instance's vehicle bound under `--fleet` (parse_fleet's value); None: unbounded."""
    if fleet == "file":
        return fi.fleet
    return fleet if isinstance(fleet, int) else None


def read_files(files: Sequence[Path], split: bool | None = None, allow_unmodelled: bool = False
               ) -> tuple[list[FileInstance], list[str]]:
    """The instances of `files` that read, and "NAME: why" for each that does not (skipped, so that
    one bad file in a folder or suite does not stop the rest)."""
    loaded, skipped = [], []
    for f in files:
        try:
            loaded.append(read_instance(f, split, allow_unmodelled=allow_unmodelled))
        except InstanceError as exc:
            skipped.append(f"{f.name}: {exc}")
    return loaded, skipped


def load_instances(spec: str, split: bool | None, num: int, seed: int, allow_unmodelled: bool = False
                   ) -> tuple[list[FileInstance], list[str]]:
    """A .vrp file, a folder of them (recursively), or a preset name (random instances); and the
    folder's files that were skipped, with why."""
    path = Path(spec)
    if path.is_file():
        return [read_instance(path, split, allow_unmodelled=allow_unmodelled)], []
    if path.is_dir():
        files = sorted(path.rglob("*.vrp"))
        if not files:
            raise InstanceError(f"{path}: no .vrp files")
        loaded, skipped = read_files(files, split, allow_unmodelled)
        if not loaded:
            raise InstanceError(f"{path}: none of its {len(files)} .vrp files reads; the first: {skipped[0]}")
        return loaded, skipped
    if spec in PRESETS:
        cfg = load_config(spec)
        # a preset across sizes: its sizes evenly (generate_sets), as the learner validates
        sets = generate_sets(cfg.problem, num, stream_seed(seed, Stream.EVAL))
        km = km_per_unit(cfg.problem)  # japan-proxy: costs in km; the model keeps the preset's frame
        out: list[FileInstance] = []
        for inst in sets:
            for i in range(inst.batch_size):
                out.append(FileInstance(
                    name=f"{spec}-{len(out):05d}", coords=inst.locs[i].double().numpy() * km,
                    demand=inst.demand[i].numpy().astype(np.int64), capacity=int(inst.capacity[i]),
                    split=cfg.problem.split, round_distances=False, frame=(np.zeros(2), km)))
        return out, []
    raise InstanceError(f"--instances {spec!r} is neither a file, a folder nor a preset")


def bks_table(path: Path | None) -> dict[str, float]:
    """Best-known values from a bks.csv above the instance (DIMACS SDVRP sets)."""
    for parent in ([path.parent, *path.parents] if path else []):
        f = parent / "bks.csv"
        if f.is_file():
            with f.open() as fh:
                return {r["instance"]: float(r["best_dimacs2022"]) for r in csv.DictReader(fh)}
    return {}


def file_reference(fi: FileInstance) -> tuple[float | None, str, int | None]:
    """The shipped `.sol` (re-costed by the validator) or the BKS table, where one exists: its
    cost, where it came from, and its number of routes (None for a table value)."""
    if fi.path is not None:
        sol = fi.path.with_suffix(".sol")
        if sol.is_file():
            routes, stated = read_solution(sol)
            try:
                cost = check_solution(fi.coords, fi.demand, fi.capacity, routes_to_actions(routes), fi.split,
                                      fi.round_distances)
                note = "" if stated is None or abs(stated - cost) < 1e-6 else f", file states {stated:g}"
                return cost, f"{sol.name} (re-costed{note})", len(routes)
            except Exception as exc:  # a defective reference file: say so, fall back to its stated cost
                return stated, f"{sol.name} (stated; invalid: {exc})", None
        table = bks_table(fi.path)
        if fi.name in table:
            return table[fi.name], "bks.csv best_dimacs2022 (upper bound)", None
    return None, "", None


def load_suite(suite: str, data_dir: Path, sets: list[str] | None, limit: int | None, num: int, seed: int
               ) -> tuple[dict[str, list[FileInstance]], list[str]]:
    """{set: instances} of a suite (smallest first, at most `limit` per set) and the files skipped
    (instances the policy cannot take, e.g. explicit distance matrices without coordinates)."""
    if suite == "random-kool20":
        return {"kool-cvrp20": load_instances("kool-cvrp20", None, num, seed)[0]}, []
    if suite not in SUITES:
        raise ConfigError(f"unknown suite {suite!r} (cvrplib, dimacs-sdvrp, random-kool20)")
    out: dict[str, list[FileInstance]] = {}
    skipped: list[str] = []
    for kind, name in SUITES[suite]:
        if sets and name not in sets:
            continue
        folder = data_dir / kind / name
        if not folder.is_dir():
            raise ConfigError(f"suite {suite}: {folder} not found (set --data-dir)")
        loaded, bad = read_files(sorted(folder.glob("*.vrp")))
        skipped += bad
        loaded.sort(key=lambda fi: (fi.num_customers, fi.name))
        out[name] = loaded[:limit] if limit else loaded
    if sets and not out:
        raise ConfigError(f"suite {suite} has no set among {sets}")
    return out, skipped
