"""Evaluate a trained policy on instance files or a preset's random instances.

    python -m launch.eval --checkpoint runs/RUN --instances common/data/instances/CVRP/A \\
        --decode greedy|sample:K|greedy-aug:A|sample-aug:K|multistart-aug:A --out DIR
        [--reference auto|none|pyvrp] [--pyvrp-time S] [--polish pyvrp:SECONDS] [--fleet file|none|K]
    python -m launch.eval --checkpoint runs/RUN --suite cvrplib|dimacs-sdvrp|random-kool20 \\
        [--sets A,P] [--limit K] --out DIR

Writes one VRPLIB `.sol` per instance (validated, re-readable by vrplib) and `summary.csv` /
`summary.json`: cost (file units and rounding), the reference cost and its source, the gap, and
the time per instance. With `--polish pyvrp:S`, PyVRP's search runs S seconds from the policy's
solution (SDVRP: two searches of S seconds, on the policy's own pieces and on capacity-sized ones;
common/vrp/reference.py) and `NAME.polished.sol` holds the best; the summary reports the polished
cost, gap and time apart from the policy's own (each `.sol` names the routes it holds).

`--fleet file` (the default) bounds the vehicles by what each file states (VEHICLES, or the classic
sets' "No of trucks: K" comment; A, B, E and P do, X and the DIMACS sets do not): the env's mask
keeps the policy's routes within it where it can (common/vrp/env.py), and PyVRP's polish and
reference get that many vehicles. `--fleet none` leaves the fleet unbounded (as in training and in
the learned-routing literature's CVRPLIB figures); `--fleet K` gives every instance K vehicles.
The summary counts the solutions beyond their fleet and those with more vehicles than the reference.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import logging
import re
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from common import data_path
from common.config import PRESETS, Config, load_config
from common.errors import ConfigError, InfeasibleSolution, InstanceError, run_main
from common.model.decoding import Decoding, get_decoding
from common.model.policy import AttentionModel, DecodeTimeout
from common.quantum.remote import GatewayClient, JobOptions, add_qpu_args, attach_gateway
from common.threads import set_threads
from common.vrp import stream_seed
from common.vrp.files import FileInstance, read_instance, read_solution, write_solution
from common.vrp.generate import generate_sets, km_per_unit
from common.vrp.haul import dedicated_trip_actions, far_customers, take_out_long_hauls
from common.vrp.reference import polish, solve_pyvrp
from common.vrp.solution import actions_to_routes, check_solution, routes_to_actions
from common.wire.auth import QPU, RunAuth
from common.wire.protocol import Stream
from common.wire.session import add_zenoh_args, session_from_args

log = logging.getLogger(__name__)


@dataclass
class EvalRow:
    name: str
    n: int
    cost: float
    reference: float | None
    reference_source: str
    gap_pct: float | None
    time_s: float
    unmodelled: tuple[str, ...] = ()  # constraints the instance states that the routes ignore
    polished: float | None = None  # the better of the policy's and PyVRP's polished routes (--polish)
    polished_gap_pct: float | None = None
    polish_s: float | None = None  # the polish's own time (on top of time_s)
    routes: int = 0  # vehicles the policy's solution uses
    reference_routes: int | None = None  # vehicles of the reference solution, where a .sol gives it
    polished_routes: int | None = None
    fleet: int | None = None  # the vehicles the routes were bounded by (--fleet); None: unbounded


def parse_decode(text: str) -> tuple[str, int]:
    """(name, count) of a `--decode` value (common/model/decoding.py holds the strategies)."""
    d = get_decoding(text)
    return d.name, d.k


def parse_polish(text: str | None) -> float:
    """`pyvrp:SECONDS` (SECONDS > 0) -> SECONDS; None -> 0 (no polish)."""
    if text is None:
        return 0.0
    name, _, num = text.partition(":")
    try:
        seconds = float(num)
    except ValueError:
        seconds = 0.0
    if name != "pyvrp" or not 0 < seconds < 1e6:
        raise ConfigError(f"--polish must be pyvrp:SECONDS with SECONDS > 0, got {text!r}")
    return seconds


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


DATA = data_path("instances")  # shipped with the package (common/data/README.md)
SUITES = {
    "cvrplib": [("CVRP", name) for name in ("A", "B", "E", "P", "X", "XML100")],
    "dimacs-sdvrp": [("SDVRP", name) for name in ("SET-1", "SET-2", "SET-4")],
}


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


def print_suite(results: dict[str, list[EvalRow]], trained_n: str) -> None:
    pol = any(r.polished is not None for rows in results.values() for r in rows)
    print(f"\n{'set':<12}{'instances':>10}{'n range':>12}{'mean gap %':>12}{'mean time s':>13}"
          + (f"{'polished gap %':>16}{'polish s':>10}" if pol else ""))
    for name, rows in results.items():
        gaps = [r.gap_pct for r in rows if r.gap_pct is not None]
        ns = [r.n for r in rows]
        gap = f"{np.mean(gaps):.2f}" if gaps else "-"
        t = np.mean([r.time_s for r in rows])
        line = f"{name:<12}{len(rows):>10}{f'{min(ns)}-{max(ns)}':>12}{gap:>12}{t:>13.3f}"
        if pol:
            pg = [r.polished_gap_pct for r in rows if r.polished_gap_pct is not None]
            ps = [r.polish_s for r in rows if r.polish_s is not None]
            line += f"{f'{np.mean(pg):.2f}' if pg else '-':>16}{f'{np.mean(ps):.3f}' if ps else '-':>10}"
        print(line)
    print(f"(the model was trained on n = {trained_n}; other sizes and shapes measure generalisation)")


@torch.no_grad()
def solve(policy: AttentionModel, fi: FileInstance, mode: str, k: int, seed: int, max_haul: float = 0.0,
          fleet: int | None = None) -> list[int]:
    """The policy's actions for one instance, `fleet` vehicles at most where the env's mask can
    keep them (None: unbounded); with `max_haul` > 0 (the file's units) customers farther than
    that from the depot get dedicated trips (first; they count against the fleet) and the policy
    routes the rest."""
    inst = fi.to_instances(fleet)
    trips: list[int] = []
    if max_haul > 0:
        limit = max_haul / fi.normalised()[1]
        trips = dedicated_trip_actions(far_customers(inst, limit)[0], inst.demand[0], float(fi.capacity))
        inst = take_out_long_hauls(inst, limit)
        if inst.fleet is not None:
            inst = replace(inst, fleet=(inst.fleet - len(actions_to_routes(trips))).clamp(min=0))
        if not bool((inst.demand > 0).any()):
            return trips
    device = policy.embed_depot.weight.device
    inst = inst.to(device)
    roll = Decoding(mode, k).run(policy, inst, seed)
    return trips + [int(a) for a in roll.actions[0].tolist()]


_UNSAFE = re.compile(r"[^A-Za-z0-9_.\-]")


def sol_path(out: Path, name: str, used: set[str]) -> Path:
    """`out/NAME.sol` for an instance NAME taken from its file, made safe: characters other than
    letters, digits, '_', '.', '-' become '_', no leading dot, at most 100 characters, a numbered
    suffix when two names collide; never outside `out` ("NAME : ../../x" gives "_.._x.sol")."""
    safe = _UNSAFE.sub("_", name).lstrip(".")[:100] or "instance"
    base, k = safe, 1
    while safe in used:
        safe = f"{base}-{k}"
        k += 1
    used.add(safe)
    path = out / f"{safe}.sol"
    if path.resolve().parent != out.resolve():
        raise InstanceError(f"instance name {name!r} does not give a file name inside {out}")
    return path


def evaluate(policy: AttentionModel, instances: list[FileInstance], mode: str, k: int, out: Path,
             reference: str, pyvrp_time: float, seed: int = 0, max_haul: float = 0.0,
             meta: dict | None = None, polish_s: float = 0.0, fleet: str | int | None = "file",
             time_limit: float | None = None, refused: list[str] | None = None) -> list[EvalRow]:
    """Solve, validate, write and compare each instance; `fleet` as `parse_fleet` gives it. An
    instance whose decoding runs past `time_limit` seconds, or whose routes the validator refuses,
    gets no `.sol` and no row: one line in `refused` (and the log), and the next instance goes on."""
    rows = []
    out.mkdir(parents=True, exist_ok=True)
    used: set[str] = set()
    bar = tqdm(instances, desc=out.name or "instances", unit="inst", leave=False, disable=None, mininterval=1.0)
    for fi in bar:  # a progress bar with an estimate on a terminal (none in logs and pipes)
        if fi.unmodelled:
            log.warning("%s states %s, which qroute does not model: its routes may break them, and the gap to a "
                        "reference that respects them means little", fi.name, " and ".join(fi.unmodelled))
        vehicles = fleet_for(fi, fleet)
        t0 = time.perf_counter()
        policy.deadline = None if time_limit is None else time.monotonic() + time_limit
        try:
            actions = solve(policy, fi, mode, k, seed, max_haul, vehicles)
            cost = fi.cost(actions)  # the validator: every customer served, every load within capacity
        except (DecodeTimeout, InfeasibleSolution, InstanceError) as exc:
            why = f"over the time limit of {time_limit:g} s" if isinstance(exc, DecodeTimeout) else str(exc)
            log.warning("%s: refused, no .sol written: %s", fi.name, why)
            if refused is not None:
                refused.append(f"{fi.path.name if fi.path else fi.name}: {why}")
            continue
        finally:
            policy.deadline = None
        dt = time.perf_counter() - t0
        ref, src, ref_routes = None, "", None
        if reference == "pyvrp":
            r = solve_pyvrp(fi.coords, fi.demand, fi.capacity, fi.split, fi.round_distances, pyvrp_time, seed,
                            vehicles)
            ref, src, ref_routes = r.cost, r.source, len(actions_to_routes(r.actions))
        elif reference == "auto":
            ref, src, ref_routes = file_reference(fi)
        decode = mode if mode == "greedy" else f"{mode}:{k}"
        path = sol_path(out, fi.name, used)
        write_solution(path, actions, cost, {"Source": f"the policy ({decode})"})
        row = EvalRow(fi.name, fi.num_customers, cost, ref, src, gap_pct(cost, ref), dt, fi.unmodelled,
                      routes=len(actions_to_routes(actions)), reference_routes=ref_routes, fleet=vehicles)
        if polish_s > 0:
            t0 = time.perf_counter()
            pol = polish(fi.coords, fi.demand, fi.capacity, fi.split, fi.round_distances, actions, polish_s, seed,
                         vehicles)
            row.polish_s = time.perf_counter() - t0
            row.polished, row.polished_gap_pct = pol.cost, gap_pct(pol.cost, ref)
            row.polished_routes = len(actions_to_routes(pol.actions))
            write_solution(path.with_suffix(".polished.sol"), pol.actions, pol.cost,
                           {"Source": f"{pol.source} ({decode})"})
        rows.append(row)
    write_summary(out, rows, {"decode": mode if mode == "greedy" else f"{mode}:{k}", "reference": reference,
                              "max_haul": max_haul, "polish": f"pyvrp:{polish_s:g}" if polish_s else None,
                              "fleet": "none" if fleet is None else fleet,
                              **(meta or {})})
    return rows


def gap_pct(cost: float, ref: float | None) -> float | None:
    return None if ref is None or ref == 0 else 100.0 * (cost - ref) / ref


def _fmt(x: float | None, spec: str) -> str:
    return "" if x is None else format(x, spec)


def write_summary(out: Path, rows: list[EvalRow], meta: dict) -> None:
    with (out / "summary.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["instance", "n", "cost", "reference", "reference_source", "gap_pct", "time_s", "unmodelled",
                    "polished_cost", "polished_gap_pct", "polish_s", "routes", "reference_routes", "polished_routes",
                    "fleet"])
        for r in rows:
            w.writerow([r.name, r.n, f"{r.cost:.6g}", _fmt(r.reference, ".6g"), r.reference_source,
                        _fmt(r.gap_pct, ".3f"), f"{r.time_s:.4f}", "; ".join(r.unmodelled), _fmt(r.polished, ".6g"),
                        _fmt(r.polished_gap_pct, ".3f"), _fmt(r.polish_s, ".4f"), r.routes,
                        _fmt(r.reference_routes, "d"), _fmt(r.polished_routes, "d"), _fmt(r.fleet, "d")])
    gaps = [r.gap_pct for r in rows if r.gap_pct is not None]
    polished = [r for r in rows if r.polished is not None]
    pgaps = [r.polished_gap_pct for r in polished if r.polished_gap_pct is not None]
    pcosts = [r.polished for r in polished if r.polished is not None]
    ptimes = [r.polish_s for r in polished if r.polish_s is not None]  # set wherever a polish ran
    summary = {
        **meta,
        "instances": len(rows),
        "mean_cost": float(np.mean([r.cost for r in rows])) if rows else None,
        "mean_gap_pct": float(np.mean(gaps)) if gaps else None,
        "mean_time_s": float(np.mean([r.time_s for r in rows])) if rows else None,
        "instances_with_unmodelled_constraints": sum(1 for r in rows if r.unmodelled),
        "polished_mean_cost": float(np.mean(pcosts)) if pcosts else None,
        "polished_mean_gap_pct": float(np.mean(pgaps)) if pgaps else None,
        "polished_mean_time_s": float(np.mean(ptimes)) if ptimes else None,
        "polish_improved": sum(1 for r in polished if r.polished is not None and r.polished < r.cost - 1e-9),
        # solutions with more vehicles than the reference's compare against a tighter problem than
        # the one solved; those beyond their fleet break a constraint the instance states
        "more_routes_than_reference": more_routes(rows, "routes"),
        "polished_more_routes_than_reference": more_routes(polished, "polished_routes"),
        "bounded_fleet": sum(1 for r in rows if r.fleet is not None),
        "beyond_fleet": beyond_fleet(rows, "routes"),
        "polished_beyond_fleet": beyond_fleet(polished, "polished_routes"),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")


def more_routes(rows: list[EvalRow], field: str) -> int:
    """How many solutions (`routes` or `polished_routes`) use more vehicles than their reference."""
    return sum(1 for r in rows if r.reference_routes is not None and (getattr(r, field) or 0) > r.reference_routes)


def beyond_fleet(rows: list[EvalRow], field: str) -> int:
    """How many solutions (`routes` or `polished_routes`) use more vehicles than their fleet bound."""
    return sum(1 for r in rows if r.fleet is not None and (getattr(r, field) or 0) > r.fleet)


def print_table(rows: list[EvalRow]) -> None:
    pol = any(r.polished is not None for r in rows)
    print(f"{'instance':<24}{'n':>5}{'cost':>12}{'reference':>12}{'gap %':>9}{'time s':>9}"
          + (f"{'polished':>12}{'gap %':>9}{'polish s':>9}" if pol else ""))
    for r in rows:
        line = (f"{r.name:<24}{r.n:>5}{r.cost:>12.6g}{_fmt(r.reference, '.6g'):>12}{_fmt(r.gap_pct, '.2f'):>9}"
                f"{r.time_s:>9.3f}")
        if pol:
            line += f"{_fmt(r.polished, '.6g'):>12}{_fmt(r.polished_gap_pct, '.2f'):>9}{_fmt(r.polish_s, '.3f'):>9}"
        print(line)
    gaps = [r.gap_pct for r in rows if r.gap_pct is not None]
    print(f"mean cost {np.mean([r.cost for r in rows]):.6g}" + (f", mean gap {np.mean(gaps):.2f} %" if gaps else ""))
    pgaps = [r.polished_gap_pct for r in rows if r.polished_gap_pct is not None]
    if pol:
        print(f"polished (the better of the policy's and PyVRP's routes): mean cost "
              f"{np.mean([r.polished for r in rows if r.polished is not None]):.6g}"
              + (f", mean gap {np.mean(pgaps):.2f} %" if pgaps else ""))
    counted = [r for r in rows if r.reference_routes is not None]
    if counted:
        pol_more = f" (polished: {more_routes(rows, 'polished_routes')})" if pol else ""
        print(f"{more_routes(rows, 'routes')} of {len(counted)} solutions{pol_more} use more vehicles than their "
              "reference (a reference with fewer vehicles may cost more)")
    bounded = [r for r in rows if r.fleet is not None]
    if bounded:
        pol_beyond = f" (polished: {beyond_fleet(rows, 'polished_routes')})" if pol else ""
        print(f"{beyond_fleet(rows, 'routes')} of {len(bounded)} solutions{pol_beyond} use more vehicles than their "
              "fleet (the env's mask could not keep them within it)")


def run_meta(a: argparse.Namespace, cfg: Config, suite: dict[str, list[FileInstance]]) -> dict:
    """What summary.json records of the run (the checkpoint, its problem, the gateway's settings);
    warns when the instances are not of the problem the model was trained on."""
    kinds = {fi.split for insts in suite.values() for fi in insts}
    if kinds - {cfg.problem.split}:
        model, other = ("SDVRP", "CVRP") if cfg.problem.split else ("CVRP", "SDVRP")
        log.warning("the model was trained on %s and some instances are %s: it routes them as the instances state, "
                    "outside its training", model, other)
    gw = a.qpu_gateway is not None
    return {"checkpoint": str(a.checkpoint), "model_problem": "sdvrp" if cfg.problem.split else "cvrp",
            "qpu_gateway": a.qpu_gateway, "qpu_layout": a.qpu_layout if gw else None,
            "qpu_shots": a.qpu_shots if gw else None}


def check_options(a: argparse.Namespace) -> None:
    """ConfigError naming the first bad combination or value of the options."""
    if (a.instances is None) == (a.suite is None):
        raise ConfigError("give exactly one of --instances and --suite")
    if a.limit is not None and a.limit < 1:
        raise ConfigError("--limit must be >= 1")
    if a.time_limit is not None and not a.time_limit > 0:
        raise ConfigError(f"--time-limit must be > 0, got {a.time_limit!r}")


def main(argv: Sequence[str] | None = None) -> int:
    from learner.checkpoint import policy_from_checkpoint

    ap = argparse.ArgumentParser(prog="python -m launch.eval", description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True, help="checkpoint file or run folder")
    ap.add_argument("--instances", default=None, help=".vrp file, folder of .vrp files, or preset name")
    ap.add_argument("--suite", default=None, help="cvrplib, dimacs-sdvrp or random-kool20 (instead of --instances)")
    ap.add_argument("--sets", default=None, help="suite sets to run, comma-separated (e.g. A,P or SET-1)")
    ap.add_argument("--limit", type=int, default=None, help="at most this many instances per set, smallest first")
    ap.add_argument("--data-dir", default=str(DATA), help="folder with CVRP/ and SDVRP/ instance sets")
    ap.add_argument("--decode", default="greedy",
                    help="greedy, sample:K, greedy-aug:A (A of the 8 symmetries; 16, 24, ..., 256: also rotated), "
                         "sample-aug:K or multistart-aug:A (A symmetries x every customer as the first stop, greedy)")
    ap.add_argument("--out", default=None,
                    help="output folder for .sol files and the summary (default: runs/eval-<time>)")
    ap.add_argument("--reference", default="auto", choices=["auto", "none", "pyvrp"],
                    help="auto: shipped .sol / bks.csv; pyvrp: solve with PyVRP")
    ap.add_argument("--pyvrp-time", type=float, default=2.0, help="PyVRP time limit per instance (s)")
    ap.add_argument("--time-limit", type=float, default=None, metavar="SECONDS",
                    help="the policy's decoding time per instance: an instance past it is refused by name (no "
                         ".sol) and the next one goes on (default: none)")
    ap.add_argument("--polish", default=None, metavar="pyvrp:SECONDS",
                    help="PyVRP's search from the policy's solution for SECONDS per instance; the better routes go "
                         "to NAME.polished.sol and are reported apart from the policy's")
    ap.add_argument("--fleet", default="file", metavar="file|none|K",
                    help="vehicles per instance: file (what each file states: VEHICLES or the classic sets' "
                         "'No of trucks'; unbounded where it states none), none (unbounded) or K (default file)")
    ap.add_argument("--num", type=int, default=100, help="instances to draw when --instances is a preset")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ignore-unmodelled", action="store_true",
                    help="route instances that state constraints qroute does not model (DISTANCE, SERVICE_TIME, ...) "
                         "as if they were absent, with a warning (default: refused)")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--max-haul-km", type=float, default=None,
                    help="customers farther than this from the depot (instance units: km for japan-proxy) get "
                         "dedicated trips and the policy routes the rest (default: the checkpoint's "
                         "problem.max_haul_km; 0: off)")
    ap.add_argument("--compile", action="store_true",
                    help="torch.compile the decoder step (~10 s per instance size; pays off for long suites)")
    ap.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N, mps or auto (default cpu)")
    ap.add_argument("--precision", default="fp32", choices=["fp32", "bf16", "auto"],
                    help="the matmuls' precision (default fp32, whatever the model was trained with: as --device, "
                         "an inference choice; bf16 decoding of one instance at a time measured 2x slower on an "
                         "AMX CPU)")
    add_qpu_args(ap)
    add_zenoh_args(ap)
    a = ap.parse_args(argv)
    set_threads(a.threads)
    mode, k = parse_decode(a.decode)
    polish_s = parse_polish(a.polish)
    fleet = parse_fleet(a.fleet)
    check_options(a)
    policy, cfg, _ = policy_from_checkpoint(a.checkpoint, compile_decoder=a.compile, device=a.device,
                                            precision=a.precision)  # the decoder's compilation: not the run's choice
    a.out = a.out or f"runs/eval-{time.strftime('%Y%m%d-%H%M%S')}"
    max_haul = cfg.problem.max_haul_km if a.max_haul_km is None else a.max_haul_km
    if max_haul < 0 or max_haul != max_haul:
        raise ConfigError(f"--max-haul-km must be >= 0, got {max_haul}")
    if max_haul:
        print(f"customers farther than {max_haul:g} from the depot get dedicated trips; the policy routes the rest")
    if a.suite:
        suite, skipped = load_suite(a.suite, Path(a.data_dir), a.sets.split(",") if a.sets else None, a.limit, a.num,
                                    a.seed)
    else:
        instances, skipped = load_instances(a.instances, None, a.num, a.seed, a.ignore_unmodelled)
        suite = {"": instances}
    with contextlib.ExitStack() as stack:
        if a.qpu_gateway:
            if not cfg.model.quantum_heads:
                raise ConfigError("--qpu-gateway: this checkpoint has no quantum encoder heads")
            session = stack.enter_context(session_from_args(a))
            auth = RunAuth.from_env().for_service(QPU)  # the run secret, or an identity key: then eval asks as it
            client = GatewayClient(session, a.qpu_gateway, JobOptions(a.qpu_layout, cfg.model.orientation, a.qpu_shots,
                                                                      timeout_s=a.qpu_timeout),
                                   auth, auth.identity or "eval")
            attach_gateway(policy, client)
            print(f"quantum heads evaluated by the QPU gateway of run {a.qpu_gateway} ({a.qpu_layout}, "
                  f"{a.qpu_shots} shots)")
        meta = run_meta(a, cfg, suite)
        results = {}
        for name, instances in suite.items():
            if name:
                print(f"\n== {name}: {len(instances)} instances")
            rows = evaluate(policy, instances, mode, k, Path(a.out) / name, a.reference, a.pyvrp_time, a.seed,
                            max_haul, meta, polish_s, fleet, a.time_limit, skipped)
            print_table(rows)
            results[name] = rows
    for line in skipped:
        print(f"skipped {line}")
    if a.suite:
        p = cfg.problem
        print_suite(results, f"{p.num_customers}..{p.num_customers_max}" if p.num_customers_max > p.num_customers
                    else str(p.num_customers))
    print(f"results in {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
