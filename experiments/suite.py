"""Issue 18's figures: a model on a standard suite, per set, with every decode the issue asks for.

    python -m experiments.suite --checkpoint pretrained/general-cvrp --suite cvrplib
    python -m experiments.suite --checkpoint pretrained/kool-sdvrp20 --suite dimacs-sdvrp --csv docs/F.csv
                               [--sets A,X] [--limit 5] [--samples 128] [--aug 8] [--polish 1]
                               [--multistart 8] [--rotations 8] [--fleet file|none]
    python -m experiments.suite --from-csv docs/suite_cvrplib_general.csv   (the tables again, nothing run)

Evaluates the model on the suite five times (evaluation/routes.py, as `launch.eval` does), one
instance at a time: `greedy`, `greedy-aug:A` with `--polish pyvrp:S` (the polish starts from the
augmented greedy routes and is reported apart from them), `sample:K` (best of K),
`multistart-aug:M` (POMO's inference: on each of M symmetries a greedy route from every customer as
the first stop) and `greedy-aug:8R` (the 8 symmetries under each of R rotations,
`Instances.augment`; `--rotations R`, 8 by default: greedy-aug:64). The last two are not the
best-of-8 augmented greedy that issue 18's targets name, so they are held to none of them. Gaps are
to the suite's reference values (CVRPLIB: the shipped `.sol` files re-costed by the validator;
DIMACS SDVRP: `bks.csv`'s best DIMACS-2022 values, upper bounds). Prints, per set, the mean gap and
the mean time per instance of each decode, checks issue 18's targets where they apply (X: augmented
greedy <= 12 %, polished <= 3 %; A, B, E, P: augmented greedy <= 8 %) and writes every instance's
rows to `--csv` (suite, set, decode, instance, n, cost, reference, reference_source, gap_pct,
time_s, routes, reference_routes, fleet). A second table splits the gaps by the reference
solution's customers per route (n / its routes; CVRPLIB only, DIMACS's references state no routes):
where a model's gap comes from.

`--fleet` is `launch.eval`'s: `file` (the default) bounds the vehicles by what each file states
(A, B, E, P: the k of the name, as their reference solutions use; X, XML100 and DIMACS state none),
`none` leaves the fleet unbounded, the convention of the learned-routing literature's CVRPLIB
figures (Kool et al., POMO), which issue 18's targets were set against.
"""

from __future__ import annotations

import argparse
import csv
import statistics
import sys
from pathlib import Path

from common.machine import describe
from common.model.decoding import get_decoding
from common.threads import set_threads
from common.vrp.env import MAX_ROTATIONS
from evaluation.instances import DATA, load_suite, parse_fleet
from evaluation.routes import EvalOptions, evaluate_suite, run_record

TARGETS = {"X": {"greedy-aug": 12.0, "polished": 3.0}, **{s: {"greedy-aug": 8.0} for s in "ABEP"}}
FIELDS = ["suite", "set", "decode", "instance", "n", "cost", "reference", "reference_source", "gap_pct", "time_s",
          "routes", "reference_routes", "fleet"]


def evaluate_decodes(checkpoint: str, suite: str, sets: str | None, limit: int, fleet: str, decodes: list[str],
                     polish_decode: str | None, polish_s: float, out: Path) -> None:
    """Each decode of `decodes` on the suite's instances into `out/<decode>/` (as `launch.eval`
    writes them, with its defaults: the shipped references, seed 0, the checkpoint's long-haul
    limit), the polish after `polish_decode` alone; the model and the instances loaded once."""
    from learner.checkpoint import policy_from_checkpoint

    policy, cfg, _ = policy_from_checkpoint(checkpoint)
    instances, skipped = load_suite(suite, DATA, sets.split(",") if sets else None, limit or None, 100, 0)
    meta = run_record(checkpoint, cfg, instances)
    for decode in decodes:
        polish_now = polish_s if decode == polish_decode else 0.0
        print(f"{decode}{f' + pyvrp:{polish_now:g} polish' if polish_now else ''}: {checkpoint} on {suite}",
              flush=True)
        opts = EvalOptions(get_decoding(decode), max_haul=cfg.problem.max_haul_km, polish_s=polish_now,
                           fleet=parse_fleet(fleet))
        evaluate_suite(policy, instances, out / decode.replace(":", ""), opts, meta, skipped)
    for line in dict.fromkeys(skipped):
        print(f"skipped {line}")


def read_rows(out: Path, suite: str, decode: str, polished: str | None) -> list[dict[str, str]]:
    """Rows of every set's summary.csv in `out`; with `polished` also the polish's rows under that name."""
    rows = []
    for f in sorted(out.glob("*/summary.csv")):
        for r in csv.DictReader(f.open()):
            base = {"suite": suite, "set": f.parent.name, "instance": r["instance"], "n": r["n"],
                    "reference": r["reference"], "reference_source": r["reference_source"],
                    "reference_routes": r["reference_routes"], "fleet": r["fleet"]}
            rows.append({**base, "decode": decode, "cost": r["cost"], "gap_pct": r["gap_pct"], "time_s": r["time_s"],
                         "routes": r["routes"]})
            if polished is not None and r["polished_cost"]:
                # the polish's time per instance includes the policy's routes it starts from
                t = float(r["time_s"]) + float(r["polish_s"])
                rows.append({**base, "decode": polished, "cost": r["polished_cost"], "gap_pct": r["polished_gap_pct"],
                             "time_s": f"{t:.4f}", "routes": r["polished_routes"]})
    return rows


def target_kind(decode: str) -> str | None:
    """Which of issue 18's targets a decode's figure is held to: `polished` (the polish of the
    augmented greedy routes), `greedy-aug` (greedy-aug:A with A <= 8: the issue's augmented greedy
    is the best of the 8 symmetries' routes), or none (rotated views, multi-start, sampling)."""
    if "polish" in decode:
        return "polished"
    name, _, num = decode.partition(":")
    return "greedy-aug" if name == "greedy-aug" and num.isdigit() and int(num) <= 8 else None


def set_means(rows: list[dict[str, str]], decodes: list[str]) -> dict[str, dict[str, dict[str, float]]]:
    """Per set (in the rows' order) and decoding: the mean gap in % over the instances with a
    reference (`gap_pct`), the mean seconds per instance over all of them (`s_per_instance`) and
    how many have a gap (`instances`); a decoding with no gap in a set is left out."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    for s in dict.fromkeys(r["set"] for r in rows):
        for d in decodes:
            got = [r for r in rows if r["set"] == s and r["decode"] == d]
            gaps = [float(r["gap_pct"]) for r in got if r["gap_pct"]]
            if gaps:
                out.setdefault(s, {})[d] = {"gap_pct": statistics.mean(gaps), "instances": len(gaps),
                                            "s_per_instance": statistics.mean(float(r["time_s"]) for r in got)}
    return out


def table(rows: list[dict[str, str]], decodes: list[str]) -> list[str]:
    sets = list(dict.fromkeys(r["set"] for r in rows))
    figures = set_means(rows, decodes)
    lines = ["| set | instances | n | " + " | ".join(decodes) + " |", "| --- " * (3 + len(decodes)) + "|"]
    failed = []
    for s in sets:
        mine = [r for r in rows if r["set"] == s]
        ns = sorted({int(r["n"]) for r in mine})
        cells = []
        for d in decodes:
            if d not in figures.get(s, {}):
                cells.append("")
                continue
            gap, t = figures[s][d]["gap_pct"], figures[s][d]["s_per_instance"]
            kind = target_kind(d)
            target = TARGETS.get(s, {}).get(kind) if kind else None
            mark = "" if target is None else (" ✓" if gap <= target else f" (target ≤ {target:g} %)")
            if target is not None and gap > target:
                failed.append(f"{s} {d}: {gap:.2f} % > {target:g} %")
            cells.append(f"{gap:.2f} %, {t:.3f} s{mark}")
        count = len({r["instance"] for r in mine})
        lines.append(f"| {s} | {count} | {ns[0]}–{ns[-1]} | " + " | ".join(cells) + " |")
    lines.append("targets missed: " + ("; ".join(failed) if failed else "none"))
    counts = []
    beyond = []
    for d in decodes:  # how often a solution uses more vehicles than its reference, or than its fleet
        got = [r for r in rows if r["decode"] == d and r["reference_routes"]]
        if got:
            more = sum(1 for r in got if int(r["routes"]) > int(r["reference_routes"]))
            counts.append(f"{d} {more} of {len(got)}")
        bounded = [r for r in rows if r["decode"] == d and r["fleet"]]
        if bounded:
            over = sum(1 for r in bounded if int(r["routes"]) > int(r["fleet"]))
            beyond.append(f"{d} {over} of {len(bounded)}")
    if counts:
        lines.append("solutions with more vehicles than their reference: " + "; ".join(counts))
    none = "none bounded (--fleet none, or no file states one)"
    lines.append("solutions beyond the fleet their file states: " + ("; ".join(beyond) if beyond else none))
    return lines


# bins of customers per route in the reference solution: [low, high)
ROUTE_LENGTHS = [(0.0, 6.0), (6.0, 10.0), (10.0, 15.0), (15.0, float("inf"))]


def by_route_length(rows: list[dict[str, str]], decodes: list[str]) -> list[str]:
    """Mean gap per decode over the instances whose reference routes hold, on average, a number of
    customers in each bin of ROUTE_LENGTHS (all sets together); [] when no row states its routes."""
    known = [r for r in rows if r["reference_routes"].isdigit() and int(r["reference_routes"]) > 0 and r["gap_pct"]]
    if not known:
        return []
    lines = ["| customers per route (reference) | instances | " + " | ".join(decodes) + " |",
             "| --- " * (2 + len(decodes)) + "|"]
    for lo, hi in ROUTE_LENGTHS:
        mine = [r for r in known if lo <= int(r["n"]) / int(r["reference_routes"]) < hi]
        if not mine:
            continue
        cells = []
        for d in decodes:
            gaps = [float(r["gap_pct"]) for r in mine if r["decode"] == d]
            cells.append(f"{statistics.mean(gaps):.2f} %" if gaps else "")
        label = f"{lo:g}–{hi:g}" if hi != float("inf") else f"≥ {lo:g}"
        lines.append(f"| {label} | {len({(r['set'], r['instance']) for r in mine})} | " + " | ".join(cells) + " |")
    return lines


def tables(rows: list[dict[str, str]], decodes: list[str]) -> list[str]:
    """What the script prints of its rows: the per-set table, then the one by route length."""
    return table(rows, decodes) + [""] + by_route_length(rows, decodes)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint")
    ap.add_argument("--suite", choices=["cvrplib", "dimacs-sdvrp"])
    ap.add_argument("--from-csv", default=None, help="print the tables of a CSV this script wrote; run nothing")
    ap.add_argument("--sets", default=None)
    ap.add_argument("--limit", type=int, default=0)
    ap.add_argument("--samples", type=int, default=128, help="best of K samples (0: no sampling)")
    ap.add_argument("--aug", type=int, default=8)
    ap.add_argument("--polish", type=float, default=1.0, help="PyVRP seconds per instance (0: no polish)")
    ap.add_argument("--multistart", type=int, default=8,
                    help="symmetries of the multi-start greedy decode, each with every first stop (0: skip)")
    ap.add_argument("--rotations", type=int, default=8,
                    help=f"also greedy-aug:8R, the 8 symmetries under R rotations (R in 2..{MAX_ROTATIONS}; 0: skip; "
                         "default 8)")
    ap.add_argument("--fleet", default="file", choices=["file", "none"],
                    help="file: the vehicles each file states (A, B, E, P); none: unbounded (default file)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default="runs/suite", help="folder for the evaluations")
    ap.add_argument("--csv", default=None, help="every instance's rows (default: OUT/suite.csv)")
    args = ap.parse_args(argv)
    if args.from_csv:
        return print_csv(Path(args.from_csv))
    if not args.checkpoint or not args.suite:
        print("suite.py: --checkpoint and --suite are required (or --from-csv)", file=sys.stderr)
        return 2
    if (args.samples < 0 or not 1 <= args.aug <= 8 or args.polish < 0 or not 0 <= args.multistart <= 8
            or not (args.rotations == 0 or 2 <= args.rotations <= MAX_ROTATIONS)):
        print("suite.py: --samples must be >= 0, --aug in 1..8, --polish >= 0, --multistart in 0..8 and "
              f"--rotations 0 or in 2..{MAX_ROTATIONS}", file=sys.stderr)
        return 2
    out = Path(args.out)
    aug, sample = f"greedy-aug:{args.aug}", f"sample:{args.samples}"
    polished = f"{aug} + pyvrp:{args.polish:g} polish" if args.polish > 0 else None
    rows: list[dict[str, str]] = []
    decodes = (["greedy", aug] + ([sample] if args.samples else [])
               + ([f"multistart-aug:{args.multistart}"] if args.multistart else [])
               + ([f"greedy-aug:{8 * args.rotations}"] if args.rotations else []))
    set_threads(args.threads)
    evaluate_decodes(args.checkpoint, args.suite, args.sets, args.limit, args.fleet, decodes,
                     aug if polished else None, args.polish,
                     out)
    for decode in decodes:
        rows += read_rows(out / decode.replace(":", ""), args.suite, decode, polished if decode == aug else None)
    path = Path(args.csv) if args.csv else out / "suite.csv"
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, FIELDS)
        w.writeheader()
        w.writerows(rows)
    decodes += [polished] if polished else []
    print(f"\n{args.checkpoint} on {args.suite}: mean gap to the reference and mean time per instance "
          f"(one instance at a time, {args.threads} threads, fleet: {args.fleet})")
    print(describe())
    for line in tables(rows, decodes):
        print(line)
    print(f"every instance: {path}")
    return 0


def print_csv(path: Path) -> int:
    try:
        with path.open(newline="") as f:
            rows = list(csv.DictReader(f))
        decodes = list(dict.fromkeys(r["decode"] for r in rows))
        lines = tables(rows, decodes)
    except (OSError, KeyError, ValueError, ZeroDivisionError, TypeError) as exc:
        print(f"suite.py: cannot read {path} as this script's CSV ({type(exc).__name__}: {exc})", file=sys.stderr)
        return 2
    print(f"{path}: mean gap to the reference per set, and by the reference's customers per route")
    for line in lines:
        print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
