"""Routing instances with a policy: each file solved by a decode (long hauls on dedicated trips,
within a fleet), the `.sol` files, the PyVRP reference and polish, the summary and its tables."""

from __future__ import annotations

import csv
import json
import logging
import re
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from common.config import Config
from common.errors import ConfigError, InfeasibleSolution, InstanceError
from common.model.decoding import Decoding
from common.model.policy import AttentionModel, DecodeTimeout
from common.vrp.files import FileInstance, write_solution
from common.vrp.haul import dedicated_trip_actions, far_customers, take_out_long_hauls
from common.vrp.reference import polish, solve_pyvrp
from common.vrp.solution import actions_to_routes
from evaluation.instances import (
    file_reference,
    fleet_for,
)

log = logging.getLogger(__name__)

_UNSAFE = re.compile(r"[^A-Za-z0-9_.\-]")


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
def solve(policy: AttentionModel, fi: FileInstance, decoding: Decoding, seed: int, max_haul: float = 0.0,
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
    roll = decoding.run(policy, inst, seed)
    return trips + [int(a) for a in roll.actions[0].tolist()]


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


@dataclass(frozen=True)
class EvalOptions:
    """How `evaluate` routes and compares: the decode, the reference (auto: the shipped `.sol` or
    bks.csv; pyvrp: PyVRP for `pyvrp_time` seconds; none), the seed, long hauls beyond `max_haul`
    (file units; 0: off) on dedicated trips, PyVRP's polish for `polish_s` seconds (0: none), the
    fleet as `parse_fleet` gives it, and the decoding time per instance (None: unbounded)."""

    decoding: Decoding = Decoding("greedy")
    reference: str = "auto"
    pyvrp_time: float = 2.0
    seed: int = 0
    max_haul: float = 0.0
    polish_s: float = 0.0
    fleet: str | int | None = "file"
    time_limit: float | None = None


def evaluate(policy: AttentionModel, instances: list[FileInstance], out: Path, opts: EvalOptions,
             meta: dict | None = None, refused: list[str] | None = None) -> list[EvalRow]:
    """Solve, validate, write and compare each instance. An instance whose decoding runs past
    `opts.time_limit` seconds, or whose routes the validator refuses, gets no `.sol` and no row:
    one line in `refused` (and the log), and the next instance goes on."""
    decoding, reference, seed, max_haul = opts.decoding, opts.reference, opts.seed, opts.max_haul
    fleet, time_limit, polish_s = opts.fleet, opts.time_limit, opts.polish_s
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
            actions = solve(policy, fi, decoding, seed, max_haul, vehicles)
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
            r = solve_pyvrp(fi.coords, fi.demand, fi.capacity, fi.split, fi.round_distances, opts.pyvrp_time, seed,
                            vehicles)
            ref, src, ref_routes = r.cost, r.source, len(actions_to_routes(r.actions))
        elif reference == "auto":
            ref, src, ref_routes = file_reference(fi)
        decode = str(decoding)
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
    write_summary(out, rows, {"decode": str(decoding), "reference": reference,
                              "max_haul": max_haul, "polish": f"pyvrp:{polish_s:g}" if polish_s else None,
                              "fleet": "none" if fleet is None else fleet,
                              **(meta or {})})
    return rows


def evaluate_suite(policy: AttentionModel, suite: dict[str, list[FileInstance]], out: Path, opts: EvalOptions,
                   meta: dict | None = None, refused: list[str] | None = None) -> dict[str, list[EvalRow]]:
    """`evaluate` on each set of a suite (name -> instances; the name "" for one set of files),
    each set in its own folder under `out`, its table printed."""
    results = {}
    for name, instances in suite.items():
        if name:
            print(f"\n== {name}: {len(instances)} instances")
        rows = evaluate(policy, instances, out / name, opts, meta, refused)
        print_table(rows)
        results[name] = rows
    return results


def run_record(checkpoint: str, cfg: Config, suite: dict[str, list[FileInstance]], qpu: dict[str, Any] | None = None
               ) -> dict[str, Any]:
    """What summary.json records of the evaluation (the checkpoint, its problem, the QPU gateway's
    settings: `qpu` holds `qpu_gateway`, `qpu_layout`, `qpu_shots` when there is one); warns when
    the instances are not of the problem the model was trained on."""
    kinds = {fi.split for insts in suite.values() for fi in insts}
    if kinds - {cfg.problem.split}:
        model, other = ("SDVRP", "CVRP") if cfg.problem.split else ("CVRP", "SDVRP")
        log.warning("the model was trained on %s and some instances are %s: it routes them as the instances state, "
                    "outside its training", model, other)
    qpu = qpu or {}
    return {"checkpoint": checkpoint, "model_problem": "sdvrp" if cfg.problem.split else "cvrp",
            "qpu_gateway": qpu.get("qpu_gateway"), "qpu_layout": qpu.get("qpu_layout"),
            "qpu_shots": qpu.get("qpu_shots")}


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
