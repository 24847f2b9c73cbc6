"""The paper's hardware experiment: one 5-node SDVRP episode with the encoder's quantum heads on a chip.

    python -m experiments.hardware_episode [--checkpoint RUN_OR_CKPT] [--layout line6 factorized]
                                      [--backend sampled|pyquil|exact] [--shots 500] [--chip aspen-8]
                                      [--noise chip] [--mitigate-readout] [--objective count|fidelity]

A depot and 4 suppliers whose demands (0.6, 0.5, 0.4, 0.3 of a truck) need two depot visits; a
`paper`-style model (3 encoder layers x 6 quantum heads); every head of every layer evaluated by a
QPU gateway (started here, on loopback Zenoh) with `--shots` shots per circuit. For each layout it
prints the circuits (pair circuits as the paper counts them: heads x layers x nodes^2, 450 here),
the measurement settings and circuit runs, the calls, the wall time, the route chosen, and
whether it equals the route of the exact (analytic) heads. Without --checkpoint it first trains
a `paper` model on 4-supplier instances for `--train-epochs` short epochs and says so.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from collections.abc import Sequence
from pathlib import Path

import torch

from common.config import load_config
from common.errors import ConfigError, run_main
from common.model.policy import AttentionModel
from common.quantum.remote import JobOptions
from common.threads import set_threads
from common.vrp.env import Instances
from common.vrp.solution import actions_to_routes
from common.wire.protocol import LAYOUTS
from experiments.gateway_loop import gateway_attached

log = logging.getLogger("experiments.hardware_episode")

LOCS = [[0.5, 0.5], [0.1, 0.2], [0.9, 0.3], [0.8, 0.85], [0.2, 0.8]]
DEMAND = [0, 6, 5, 4, 3]  # tenths of the capacity (10 units): 1.8 trucks in total
ROUNDS = {"line6": 1, "4q": 1, "factorized": 2}


def episode_instance() -> Instances:
    return Instances(torch.tensor([LOCS]), torch.tensor([DEMAND], dtype=torch.float32), torch.tensor([10.0]), True)


def get_policy(args: argparse.Namespace, run_dir: Path) -> tuple[AttentionModel, str]:
    """(policy, where it came from): a checkpoint's, or a small `paper` model trained here."""
    from learner.checkpoint import policy_from_checkpoint
    from learner.trainer import Trainer

    if args.checkpoint:
        policy, cfg, _ = policy_from_checkpoint(args.checkpoint)
        if cfg.model.quantum_heads == 0:
            raise ConfigError(f"{args.checkpoint} has no quantum encoder heads")
        return policy, f"checkpoint {args.checkpoint}"
    cfg = load_config("paper", overrides=["problem.num_customers=4", f"train.epochs={args.train_epochs}",
                                          "train.batches_per_epoch=25", "train.val_size=256", "train.ttest_size=512"])
    t = Trainer(cfg, run_dir, progress=False)
    rows = t.run()
    t.core.policy.eval()
    return t.core.policy, (f"a `paper` model trained here for {args.train_epochs} epochs x 25 batches x 128 on "
                           f"4-supplier "
                      f"instances (val cost {rows[-1]['val_cost']:.3f})")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m experiments.hardware_episode", description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--layout", nargs="+", default=["line6", "factorized"], choices=LAYOUTS)
    ap.add_argument("--backend", default="sampled", choices=("exact", "sampled", "pyquil"))
    ap.add_argument("--target", default="pyqvm")
    ap.add_argument("--chip", default="aspen-8")
    ap.add_argument("--shots", type=int, default=500)
    ap.add_argument("--noise", default="none", choices=("none", "chip", "chip-gates"),
                    help="sampled: noiseless, or the chip's calibrated noise (readout, gates, reset), folded per slot "
                         "(chip) or each gate's channel where it acts (chip-gates)")
    ap.add_argument("--mitigate-readout", action="store_true",
                    help="symmetrised readout and the correction calibrated on the same noisy backend")
    ap.add_argument("--objective", default="count", choices=("count", "fidelity"),
                    help="packing: most placements, or then the best estimated success")
    ap.add_argument("--rounds", type=int, default=None, help="rounds per call (default: 1 line6/4q, 2 factorized)")
    ap.add_argument("--train-epochs", type=int, default=3)
    ap.add_argument("--runs-dir", default="runs")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None, metavar="FILE", help="also write the figures per layout as JSON here")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    from qpu_gateway.backends import Noise, make_backend
    from qpu_gateway.calibration import calibrate_readout
    from qpu_gateway.core import GatewayOptions
    from qpu_gateway.topology import load_chip

    args = build_parser().parse_args(argv)
    if args.shots < 1 and args.backend != "exact":
        raise ConfigError("--shots must be >= 1")
    if (args.noise != "none" or args.mitigate_readout) and args.backend != "sampled":
        raise ConfigError("--noise chip and --mitigate-readout are for the sampled backend")
    set_threads(2)
    torch.manual_seed(args.seed)
    chip = load_chip(args.chip)
    if args.noise != "none" and not chip.calibrated:
        raise ConfigError(f"--noise chip: {chip.name} carries no calibration")
    policy, origin = get_policy(args, Path(args.runs_dir) / f"hardware-{time.strftime('%Y%m%d-%H%M%S')}")
    policy.eval()
    inst = episode_instance()
    with torch.no_grad():
        exact = policy.decode(inst, "greedy")
    exact_route = actions_to_routes(exact.actions[0].tolist())
    print(f"model: {origin}")
    print(f"instance: depot + 4 suppliers, demands {[d / 10 for d in DEMAND[1:]]} (capacity 1)")
    print(f"exact heads: route {exact_route}, cost {float(exact.cost[0]):.4f}")
    from common.model.attention import QuantumCompat

    qheads = [m for m in policy.modules() if isinstance(m, QuantumCompat)]
    layers, heads, orientation = len(qheads), qheads[0].num_heads, qheads[0].orientation
    shots = 0 if args.backend == "exact" else args.shots
    figures: dict[str, dict] = {}
    for layout in args.layout:
        rounds = args.rounds or ROUNDS[layout]
        backend = make_backend(args.backend, Noise(symmetrize=args.mitigate_readout, chip=args.noise != "none",
                                                   gates=args.noise == "chip-gates"),
                               seed=args.seed,
                               target=args.target)
        correction = calibrate_readout(backend, chip, 20000) if args.mitigate_readout else None
        options = GatewayOptions(window_ms=2.0, rounds=rounds, objective=args.objective)
        with gateway_attached(policy, chip, backend, options, JobOptions(layout, orientation, shots), correction,
                              "hardware") as (gw, client):
            t0 = time.perf_counter()
            with torch.no_grad():
                hw = policy.decode(inst, "greedy")
            wall = time.perf_counter() - t0
        route = actions_to_routes(hw.actions[0].tolist())
        st = client.history
        runs = sum(s["circuits"] for s in st)
        calls = sum(s["calls"] for s in st)
        n = inst.num_nodes
        pair_circuits = layers * heads * n * n
        settings = st[0]["settings"] if st else {}
        print(f"{layout} on {chip.name} ({gw.backend.describe()}, {shots} shots, {rounds} round(s)/call, "
              f"{gw.packing(layout).count} placements/call):")
        if layout == "factorized":
            print(f"  circuits: {layers * heads * n * 2} state circuits ({layers} layers x {heads} heads x {n} nodes x "
                  f"key+query) instead of {pair_circuits} pair circuits; settings per state {settings}; "
                  f"{runs} circuit runs")
        else:
            print(f"  circuits: {pair_circuits} pair circuits ({layers} layers x {heads} heads x {n}x{n}); settings "
                  f"per circuit {settings.get('pair')} of 3 (the others vanish for this orientation); {runs} runs")
        print(f"  calls: {calls}; wall time {wall:.1f} s")
        print(f"  route {route}, cost {float(hw.cost[0]):.4f}; "
              f"{'equals' if route == exact_route else 'DIFFERS from'} the exact heads' route")
        figures[layout] = {"pair_circuits": pair_circuits, "state_circuits": layers * heads * n * 2,
                           "settings": settings, "circuit_runs": runs, "calls": calls, "rounds": rounds,
                           "placements_per_call": gw.packing(layout).count, "route": route,
                           "cost": float(hw.cost[0]), "exact_cost": float(exact.cost[0]), "noise": args.noise,
                           "mitigated": args.mitigate_readout, "objective": args.objective,
                           "equals_exact_route": route == exact_route, "wall_s": wall}
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
