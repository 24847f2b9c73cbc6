"""Route cost against shots and against noise, with the encoder's quantum heads on the QPU gateway.

    python -m experiments.qpu_study [--instances 6] [--shots 50 100 200 500 1000 2000 5000]
                               [--noise 0 0.005 0.01 0.02 0.05] [--layout factorized] [--out runs/qpu-study]
    python -m experiments.qpu_study --chip-study [--gate-noise] [--instances 6] [--noise-shots 500] [--repeats 1]

A fixed set of 5-node SDVRP instances (the paper distribution with 4 suppliers) and one
`paper`-style model (from --checkpoint, or trained here briefly as in experiments.hardware_episode).
Each configuration decodes every instance greedily with its heads evaluated by an in-process
gateway on Aspen-8 (sampled backend): first with noiseless sampling at each shot count, then at
`--noise-shots` shots with depolarising error p per two-qubit gate and readout error p (both
directions). Writes study.csv (one row per configuration: mean cost, gap to the exact heads, share
of routes equal to the exact heads' routes) and study.png. `--chip-study`: instead Aspen-8's own
calibrated noise (qpu_gateway/fidelity.py), `line6` against `factorized`, readout mitigation off
and on, packing by count against by fidelity (chip_study.csv; with `--gate-noise` each gate's
channel where it acts, chip_study_gates.csv), each `--repeats` times with other sampling seeds: which
jobs share a call depends on when they reach the gateway, so two runs of one seed differ too.
"""

from __future__ import annotations

import argparse
import csv
import time
from collections.abc import Sequence
from pathlib import Path

import torch

from common.config import load_config
from common.errors import ConfigError, run_main
from common.quantum.remote import JobOptions
from common.threads import set_threads
from common.vrp import generate
from common.wire.protocol import LAYOUTS
from experiments.gateway_loop import gateway_attached


def decode_with_gateway(policy, inst, chip, backend, layout: str, shots: int, rounds: int,  # -> Rollout
                        correction=None, objective: str = "count"):
    from qpu_gateway.core import GatewayOptions

    # the model's own orientation, as actors send it
    orientation = next((m.orientation for m in policy.modules() if hasattr(m, "orientation")), "QK")
    with gateway_attached(policy, chip, backend, GatewayOptions(window_ms=5.0, rounds=rounds, objective=objective),
                          JobOptions(layout, orientation, shots), correction) as (gw, _), torch.no_grad():
        out = policy.decode(inst, "greedy")
    return out, gw.counters.calls


def main(argv: Sequence[str] | None = None) -> int:
    from experiments.hardware_episode import get_policy
    from qpu_gateway.backends import Noise, make_backend
    from qpu_gateway.topology import load_chip

    ap = argparse.ArgumentParser(prog="python -m experiments.qpu_study", description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--train-epochs", type=int, default=3)
    ap.add_argument("--instances", type=int, default=6)
    ap.add_argument("--shots", type=int, nargs="+", default=[50, 100, 200, 500, 1000, 2000, 5000])
    ap.add_argument("--noise", type=float, nargs="+", default=[0.0, 0.005, 0.01, 0.02, 0.05])
    ap.add_argument("--noise-shots", type=int, default=500)
    ap.add_argument("--layout", default="factorized", choices=LAYOUTS)
    ap.add_argument("--out", default="runs/qpu-study")
    ap.add_argument("--runs-dir", default="runs")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--chip-study", action="store_true",
                    help="instead: Aspen-8's calibrated noise, line6 against factorized, with and without readout "
                         "mitigation, packing by count against by fidelity (chip_study.csv)")
    ap.add_argument("--repeats", type=int, default=1,
                    help="--chip-study: each configuration this many times, sampling seeds --seed, --seed + 1, ...")
    ap.add_argument("--gate-noise", action="store_true",
                    help="--chip-study: the gates' channels where they act (qpu_gateway/density.py), not folded "
                         "per slot (chip_study_gates.csv)")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        raise ConfigError("--repeats must be >= 1")
    set_threads(2)
    torch.manual_seed(args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    policy, origin = get_policy(args, out / "model")
    policy.eval()
    inst = generate(load_config("paper", overrides=["problem.num_customers=4"]).problem, args.instances, 777)
    with torch.no_grad():
        exact = policy.decode(inst, "greedy")
    chip = load_chip("aspen-8")
    if args.chip_study:
        return chip_study(policy, inst, exact, chip, args, out, origin)
    rounds = 2 if args.layout == "factorized" else 1
    rows = []
    configs = [("shots", s, 0.0) for s in args.shots] + [("noise", args.noise_shots, p) for p in args.noise]
    print(f"model: {origin}; {args.instances} instances; exact heads' mean cost {float(exact.cost.mean()):.4f}")
    for study, shots, p in configs:
        backend = make_backend("sampled", Noise(p01=p, p10=p, depolarizing=p), seed=args.seed)
        t0 = time.perf_counter()
        hw, calls = decode_with_gateway(policy, inst, chip, backend, args.layout, shots, rounds)
        same = same_routes(hw, exact)
        row = {"study": study, "shots": shots, "noise": p, "mean_cost": float(hw.cost.mean()),
               "exact_cost": float(exact.cost.mean()),
               "gap_pct": 100 * float((hw.cost / exact.cost - 1).mean()), "same_route": same / args.instances,
               "calls": calls, "wall_s": time.perf_counter() - t0}
        rows.append(row)
        print(f"{study:5s} shots {shots:5d} noise {p:.3f}: cost {row['mean_cost']:.4f} (gap {row['gap_pct']:+.2f} %), "
              f"{same}/{args.instances} routes as exact, {calls} calls, {row['wall_s']:.0f} s", flush=True)
    with (out / "study.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    plot(rows, out / "study.png", args)
    print(f"wrote {out / 'study.csv'} and {out / 'study.png'}")
    return 0


def same_routes(hw, exact) -> int:  # Rollouts
    """Instances whose whole action sequence (depot visits included, the padding after the final
    return dropped) equals the exact heads'."""
    def route(a: torch.Tensor) -> list[int]:
        seq = a.tolist()
        while seq and seq[-1] == 0:
            seq.pop()
        return seq

    return sum(route(hw.actions[i]) == route(exact.actions[i]) for i in range(exact.actions.shape[0]))


def same_costs(hw, exact) -> int:  # Rollouts
    """Instances whose cost equals the exact heads' (to 1e-5 of it): the same tours, perhaps in
    another order or direction, which `same_routes` counts as different."""
    return int(((hw.cost - exact.cost).abs() <= 1e-5 * exact.cost.abs()).sum())


def chip_study(policy, inst, exact, chip, args: argparse.Namespace, out: Path, origin: str) -> int:
    """Route agreement and cost gap under the chip's calibrated noise (qpu_gateway/fidelity.py)."""
    from qpu_gateway.backends import Noise, make_backend
    from qpu_gateway.calibration import calibrate_readout

    rows = []
    print(f"model: {origin}; {args.instances} instances; exact heads' mean cost {float(exact.cost.mean()):.4f}; "
          f"{chip.describe()}; {args.noise_shots} shots")
    configs = [(layout, noise, mitigate, objective) for layout in ("line6", "factorized")
               for noise, mitigate, objective in (("none", False, "count"), *(("chip", m, o) for m in (False, True)
                                                                             for o in ("count", "fidelity")))]
    for layout, noise, mitigate, objective in configs:
        for rep in range(args.repeats):
            backend = make_backend("sampled", Noise(symmetrize=mitigate, chip=noise == "chip",
                                                    gates=noise == "chip" and args.gate_noise), seed=args.seed + rep)
            correction = calibrate_readout(backend, chip, 20000) if mitigate else None
            t0 = time.perf_counter()
            hw, calls = decode_with_gateway(policy, inst, chip, backend, layout, args.noise_shots,
                                            2 if layout == "factorized" else 1, correction, objective)
            same = same_routes(hw, exact)
            tied = same_costs(hw, exact)
            row = {"layout": layout, "noise": noise, "mitigated": mitigate, "objective": objective,
                   "shots": args.noise_shots, "repeat": rep,
                   "mean_cost": float(hw.cost.mean()), "exact_cost": float(exact.cost.mean()),
                   "gap_pct": 100 * float((hw.cost / exact.cost - 1).mean()), "same_route": same / args.instances,
                   "same_cost": tied / args.instances, "calls": calls, "wall_s": time.perf_counter() - t0}
            rows.append(row)
            print(f"{layout:10s} noise {noise:4s} mitigation {'on ' if mitigate else 'off'} packing {objective:8s} "
                  f"repeat {rep}: cost {row['mean_cost']:.4f} (gap {row['gap_pct']:+.2f} %), {same}/{args.instances} "
                  f"routes as exact, {tied} costs as exact, {calls} calls, {row['wall_s']:.1f} s", flush=True)
    if args.repeats > 1:  # the shots, and which jobs share a call (the gateway's window), differ between repeats
        print(f"over {args.repeats} repeats (sampling seeds {args.seed}..{args.seed + args.repeats - 1}):")
        for layout, noise, mitigate, objective in configs:
            mine = [r for r in rows if (r["layout"], r["noise"], r["mitigated"], r["objective"])
                    == (layout, noise, mitigate, objective)]
            same_n = [round(r["same_route"] * args.instances) for r in mine]
            tied_n = [round(r["same_cost"] * args.instances) for r in mine]
            gaps = [r["gap_pct"] for r in mine]
            print(f"  {layout:10s} noise {noise:4s} mitigation {'on ' if mitigate else 'off'} packing {objective:8s}: "
                  f"routes as exact {'/'.join(map(str, same_n))} of {args.instances} "
                  f"(mean {sum(same_n) / len(same_n):.1f}), costs as exact {'/'.join(map(str, tied_n))}, "
                  f"gap {min(gaps):+.2f} .. {max(gaps):+.2f} % (mean {sum(gaps) / len(gaps):+.2f} %)")
    path = out / ("chip_study_gates.csv" if args.gate_noise else "chip_study.csv")
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print(f"wrote {path}")
    return 0


def plot(rows: list[dict], path: Path, args: argparse.Namespace) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4), dpi=110)
    for ax, study, x in ((axes[0], "shots", "shots"), (axes[1], "noise", "noise")):
        rs = [r for r in rows if r["study"] == study]
        ax.plot([r[x] for r in rs], [r["gap_pct"] for r in rs], "o-", label="gap to exact heads (%)")
        ax2 = ax.twinx()
        ax2.plot([r[x] for r in rs], [100 * r["same_route"] for r in rs], "s--", color="tab:orange",
                 label="routes equal to exact (%)")
        ax2.set_ylim(0, 105)
        ax.set_xlabel("shots per circuit" if study == "shots" else
                      f"depolarising and readout error p ({args.noise_shots} shots)")
        if study == "shots":
            ax.set_xscale("log")
        ax.set_ylabel("mean cost gap (%)")
        ax2.set_ylabel("routes equal to the exact heads' (%)")
        ax.grid(alpha=0.3)
    axes[0].set_title(f"{args.layout} heads on Aspen-8, noiseless sampling")
    axes[1].set_title("noise")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(run_main(main))
