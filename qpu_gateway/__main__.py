"""The QPU gateway service: actors' quantum-head circuit jobs, packed onto a chip, run, answered.

    python -m qpu_gateway --run-id RUN [--chip aspen-8|square:7x12|line:N|FILE] [--backend sampled]
                          [--target pyqvm|QPU-NAME] [--window-ms 5] [--rounds 1] [--listen ENDPOINT]

Backends: `exact` (closed form), `sampled` (exact probabilities + shots, optional noise:
`--readout-p01/--readout-p10/--depolarizing`, or `--noise chip` from the chip's calibration),
`pyquil` (pyquil's QuantumComputer: `--target pyqvm` offline, or a QCS QPU name with credentials).
Packing: `--objective count|fidelity|threshold [--threshold F]` (qpu_gateway/packing.py); see the
plan with `python -m qpu_gateway.plan --layout L --json`.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from common.errors import ConfigError, require_positive, run_main
from common.rerun_log import Recorder, actor_ids, add_rerun_args, open_recording
from common.role import start_role, stop_on_signals
from common.wire.auth import add_auth_args
from common.wire.session import add_zenoh_args, session_from_args

if TYPE_CHECKING:
    from qpu_gateway.core import Gateway

log = logging.getLogger("qpu_gateway")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m qpu_gateway", description=__doc__.split("\n\n")[0])
    ap.add_argument("--run-id", required=True)
    ap.add_argument("--chip", default="aspen-8", help="aspen-8, square:RxC, line:N, or an ISA/JSON/edge-list file")
    ap.add_argument("--backend", default="sampled", choices=("exact", "sampled", "pyquil"))
    ap.add_argument("--target", default="pyqvm", help="pyquil backend: pyqvm, or a QCS QPU name")
    ap.add_argument("--window-ms", type=float, default=5.0, help="batching window")
    ap.add_argument("--max-batch", type=int, default=64, help="jobs per batch at most")
    ap.add_argument("--max-queue", type=int, default=256, help="queued jobs before 'busy' replies")
    ap.add_argument("--max-job-work", type=float, default=None,
                    help="a job's budget in shot-equivalents, circuits x (1000 + shots) (default 6e7); larger jobs "
                         "get an error reply")
    ap.add_argument("--client-share", type=float, default=0.5,
                    help="the share of the queued work one client may hold (0, 1]")
    ap.add_argument("--rounds", type=int, default=1, help="rounds per call (active RESET between rounds)")
    ap.add_argument("--readout-p01", type=float, default=0.0, help="sampled: P(read 1 | 0)")
    ap.add_argument("--readout-p10", type=float, default=0.0, help="sampled: P(read 0 | 1)")
    ap.add_argument("--depolarizing", type=float, default=0.0, help="sampled: depolarising error per 2q gate")
    ap.add_argument("--noise", default="manual", choices=("manual", "chip", "chip-gates"),
                    help="sampled: the --readout-*/--depolarizing values (manual), or the chip's calibration: readout "
                         "from fRO, gates from fRB/fCZ/fXY, reset from fAR, folded into one channel per slot (chip: "
                         "qpu_gateway/fidelity.py) or each gate's channel where it acts (chip-gates: "
                         "qpu_gateway/density.py)")
    ap.add_argument("--objective", default="count", choices=("count", "fidelity", "threshold"),
                    help="packing: most placements (count), then the best estimated success (fidelity), or only "
                         "placements scoring >= --threshold")
    ap.add_argument("--threshold", type=float, default=0.0, help="with --objective threshold: the least score")
    ap.add_argument("--mitigate-readout", action="store_true",
                    help="symmetrised readout + calibrated correction of parity means")
    ap.add_argument("--calibration-shots", type=int, default=20000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--runs-dir", default="runs", help="where the run's folder is (for the Rerun recording)")
    add_rerun_args(ap)
    add_zenoh_args(ap)
    add_auth_args(ap)
    return ap


def make_gateway(args: argparse.Namespace, recorder: Recorder | None = None) -> Gateway:
    """The gateway's core the options describe (every bad value a one-line ConfigError)."""
    from qpu_gateway.admission import MAX_JOB_WORK
    from qpu_gateway.backends import Noise, make_backend
    from qpu_gateway.calibration import calibrate_readout
    from qpu_gateway.core import Gateway, GatewayOptions
    from qpu_gateway.topology import load_chip

    require_positive(args, "window_ms", "max_batch", "max_queue", "rounds", "calibration_shots")
    if args.max_job_work is not None and not args.max_job_work >= 1:
        raise ConfigError(f"--max-job-work must be >= 1, got {args.max_job_work!r}")
    if not 0 < args.client_share <= 1:
        raise ConfigError(f"--client-share must be in (0, 1], got {args.client_share!r}")
    if not 0.0 <= args.threshold <= 1.0:
        raise ConfigError(f"--threshold must be in [0, 1], got {args.threshold!r}")
    chip = load_chip(args.chip)
    if args.noise in ("chip", "chip-gates"):
        if args.backend != "sampled":
            raise ConfigError("--noise chip is for the sampled backend")
        if not chip.calibrated:
            raise ConfigError(f"--noise chip: {chip.name} carries no calibration (an ISA, or a chip file with "
                              "fidelities)")
        if args.readout_p01 or args.readout_p10 or args.depolarizing:
            raise ConfigError("--noise chip takes the noise from the calibration: drop --readout-*/--depolarizing")
    if args.objective != "count" and not chip.calibrated:
        log.warning("--objective %s on %s, which carries no calibration: every placement scores 1", args.objective,
                    chip.name)
    noise = Noise(args.readout_p01, args.readout_p10, args.depolarizing, symmetrize=args.mitigate_readout,
                  chip=args.noise in ("chip", "chip-gates"), gates=args.noise == "chip-gates")
    backend = make_backend(args.backend, noise, args.seed, args.target)
    correction = calibrate_readout(backend, chip, args.calibration_shots) if args.mitigate_readout else None
    work = int(args.max_job_work) if args.max_job_work is not None else MAX_JOB_WORK
    options = GatewayOptions(args.window_ms, args.max_batch, args.max_queue, args.rounds, max_job_work=work,
                             client_share=args.client_share, objective=args.objective, threshold=args.threshold)
    return Gateway(chip, backend, options, correction, recorder)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    role = start_role(args, "gateway", 1)
    run_id = role.run_id
    from qpu_gateway.service import GatewayServer

    gw = make_gateway(args, open_recording(run_id, "gateway", args.rerun, Path(args.runs_dir) / run_id, args.rerun_url,
                                        actors=actor_ids(args.rerun_actors), max_mb=args.rerun_max_mb))
    log.info("%s; backend %s", gw.chip.describe(), gw.backend.describe())
    gw.log_chip()
    with session_from_args(args) as session:
        stop_on_signals(gw.stop, "gateway")
        try:
            GatewayServer(gw, role.auth).serve(session, run_id)
        finally:
            gw.recorder.close()
    c = gw.counters.to_dict()
    log.info("stopped: %d jobs answered, %d errors, %d busy, %d timeouts, %d calls, %d circuits, %d shots",
             c["answered"], c["errors"], c["busy"], c["timeouts"], c["calls"], c["circuits"], c["shots"])
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
