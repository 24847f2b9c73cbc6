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
import logging
import time
from collections.abc import Sequence
from pathlib import Path

from common.errors import ConfigError, run_main
from common.model.decoding import get_decoding
from common.quantum.remote import GatewayClient, JobOptions, add_qpu_args, attach_gateway
from common.threads import set_threads
from common.wire.auth import QPU, RunAuth
from common.wire.session import add_zenoh_args, session_from_args
from evaluation.instances import (
    DATA,
    load_instances,
    load_suite,
    parse_fleet,
)
from evaluation.routes import EvalOptions, evaluate_suite, parse_polish, print_suite, run_record

log = logging.getLogger(__name__)


def check_options(args: argparse.Namespace) -> None:
    """ConfigError naming the first bad combination or value of the options."""
    if (args.instances is None) == (args.suite is None):
        raise ConfigError("give exactly one of --instances and --suite")
    if args.limit is not None and args.limit < 1:
        raise ConfigError("--limit must be >= 1")
    if args.time_limit is not None and not args.time_limit > 0:
        raise ConfigError(f"--time-limit must be > 0, got {args.time_limit!r}")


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
    args = ap.parse_args(argv)
    set_threads(args.threads)
    decoding = get_decoding(args.decode)
    polish_s = parse_polish(args.polish)
    fleet = parse_fleet(args.fleet)
    check_options(args)
    policy, cfg, _ = policy_from_checkpoint(args.checkpoint, compile_decoder=args.compile, device=args.device,
                                            precision=args.precision)  # the decoder's compilation: not the run's choice
    args.out = args.out or f"runs/eval-{time.strftime('%Y%m%d-%H%M%S')}"
    max_haul = cfg.problem.max_haul_km if args.max_haul_km is None else args.max_haul_km
    if max_haul < 0 or max_haul != max_haul:
        raise ConfigError(f"--max-haul-km must be >= 0, got {max_haul}")
    if max_haul:
        print(f"customers farther than {max_haul:g} from the depot get dedicated trips; the policy routes the rest")
    if args.suite:
        suite, skipped = load_suite(args.suite, Path(args.data_dir), args.sets.split(",") if args.sets else None,
                                    args.limit, args.num,
                                    args.seed)
    else:
        instances, skipped = load_instances(args.instances, None, args.num, args.seed, args.ignore_unmodelled)
        suite = {"": instances}
    with contextlib.ExitStack() as stack:
        if args.qpu_gateway:
            if not cfg.model.quantum_heads:
                raise ConfigError("--qpu-gateway: this checkpoint has no quantum encoder heads")
            session = stack.enter_context(session_from_args(args))
            auth = RunAuth.from_env().for_service(QPU)  # the run secret, or an identity key: then eval asks as it
            client = GatewayClient(session, args.qpu_gateway, JobOptions(args.qpu_layout, cfg.model.orientation,
                                                                         args.qpu_shots,
                                                                      timeout_s=args.qpu_timeout),
                                   auth, auth.identity or "eval")
            attach_gateway(policy, client)
            print(f"quantum heads evaluated by the QPU gateway of run {args.qpu_gateway} ({args.qpu_layout}, "
                  f"{args.qpu_shots} shots)")
        qpu = {"qpu_gateway": args.qpu_gateway, "qpu_layout": args.qpu_layout, "qpu_shots": args.qpu_shots} \
            if args.qpu_gateway else None
        opts = EvalOptions(decoding, args.reference, args.pyvrp_time, args.seed, max_haul, polish_s, fleet,
                           args.time_limit)
        results = evaluate_suite(policy, suite, Path(args.out), opts, run_record(str(args.checkpoint), cfg, suite, qpu),
                                 skipped)
    for line in skipped:
        print(f"skipped {line}")
    if args.suite:
        p = cfg.problem
        print_suite(results, f"{p.num_customers}..{p.num_customers_max}" if p.num_customers_max > p.num_customers
                    else str(p.num_customers))
    print(f"results in {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
