"""Long hauls on the japan-proxy: does serving far suppliers by dedicated trips stabilise training?

    python -m experiments.haul_study --max-haul-km 300 --seeds 2 --epochs E [--batches B] [--set ...]

The paper reports that long hauls (Hiroshima-Anjo) make training on the real supply chain
unstable. This trains the `japan-proxy` preset twice per seed on the same instance stream:
`all` (the policy routes every supplier) and `haul-K` (suppliers farther than K km get dedicated
out-and-back trips, common/vrp/haul.py, and the policy routes the rest). Both are validated each
epoch on one common set of full 12-supplier instances, in km of the whole solution (dedicated trips
included), so the curves compare like with like. After training, the `all` models are also
scored with the dedicated trips applied at test time only.

Instability is reported per run: the total and the largest epoch-to-epoch rise of the validation
cost, the spread of the REINFORCE advantage (cost - baseline, km), and the gradient norms. Writes
`runs/<id>/haul.csv` (per run and epoch), `runs/<id>/haul.png` and `runs/<id>/haul_summary.csv`.
"""

from __future__ import annotations

import csv
import statistics
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from common.config import Config, load_config
from common.errors import ConfigError, run_main
from common.vrp import Instances, generate, stream_seed
from common.vrp.generate import km_per_unit
from common.vrp.haul import far_customers, take_out_long_hauls
from experiments.compare_heads import build_parser, study_args, study_folder
from experiments.harness import VAL_TAG, run_variants
from experiments.report import plot

SUMMARY = ["kind", "seed", "val_km_untrained", "val_km_final", "val_km_best", "val_rise_total_km",
           "val_rise_max_km", "advantage_std_km", "grad_norm_mean", "grad_norm_max", "val_km_with_trips_at_test"]


def variant_configs(preset: str, max_haul_km: float, overrides: list[str]) -> dict[str, Config]:
    plain = load_config(preset, overrides=[*overrides, "problem.max_haul_km=0"])
    if plain.problem.source != "japan-proxy":
        raise ConfigError(f"the haul study needs a japan-proxy preset, {preset!r} samples {plain.problem.source}")
    haul = load_config(preset, overrides=[*overrides, f"problem.max_haul_km={max_haul_km}"])
    return {"all": plain, f"haul-{max_haul_km:g}": haul}


def run_rows(rows: list[dict[str, Any]], kind: str, seed: int) -> list[dict[str, Any]]:
    return sorted((r for r in rows if r["kind"] == kind and int(r["seed"]) == seed), key=lambda r: int(r["epoch"]))


def stability(rows: list[dict[str, Any]], km: float) -> dict[str, float]:
    """One run's instability figures from its per-epoch rows (epoch -1: untrained)."""
    val = [float(r["val_cost"]) * km for r in rows]
    trained = [r for r in rows if int(r["epoch"]) >= 0]
    rises = [max(0.0, b - a) for a, b in zip(val[1:], val[2:])]  # after the first trained epoch
    return {
        "val_km_untrained": val[0], "val_km_final": val[-1], "val_km_best": min(val),
        "val_rise_total_km": sum(rises), "val_rise_max_km": max(rises, default=0.0),
        "advantage_std_km": statistics.fmean(float(r["advantage_std"]) for r in trained) * km,
        "grad_norm_mean": statistics.fmean(float(r["grad_norm"]) for r in trained),
        "grad_norm_max": max(float(r["grad_norm_max"]) for r in trained),
    }


@torch.no_grad()
def score_with_trips(run_dir: Path, val_full: Instances, limit: float) -> float:
    """Greedy cost of a trained `all` model when the long hauls get dedicated trips at test time."""
    from learner.checkpoint import policy_from_checkpoint

    policy, _, _ = policy_from_checkpoint(run_dir)
    return float(policy.decode(take_out_long_hauls(val_full, limit), "greedy").cost.mean())


def main(argv: Sequence[str] | None = None) -> int:
    ap = build_parser("python -m experiments.haul_study", __doc__.split("\n\n")[0], "japan-proxy", 2)
    ap.add_argument("--max-haul-km", type=float, default=300.0)
    args, overrides = study_args(ap, argv)
    if not args.max_haul_km > 0:
        raise ConfigError(f"--max-haul-km must be > 0, got {args.max_haul_km}")
    configs = variant_configs(args.preset, args.max_haul_km, overrides)
    plain = configs["all"]
    km = km_per_unit(plain.problem)
    limit = args.max_haul_km / km
    val_full = generate(plain.problem, args.val_size, stream_seed(plain.train.seed, VAL_TAG))
    val_sets = {k: (val_full if k == "all" else take_out_long_hauls(val_full, limit)) for k in configs}
    far = far_customers(val_full, limit)
    out = study_folder(args, "haul", "haul.csv")
    print(f"haul study folder: {out}")
    print(f"validation: {args.val_size} instances, {int(far.any(1).sum())} with a supplier beyond "
          f"{args.max_haul_km:g} km "
          f"({int(far.sum())} such suppliers)")
    t0 = time.perf_counter()
    rows = run_variants(configs, args.seeds, out, val_sets, args.progress, csv_name="haul.csv", jobs=args.jobs,
                        threads=args.threads)
    kinds = list(configs)
    plot([{**r, "val_cost": float(r["val_cost"]) * km} for r in rows], out / "haul.png",
         f"{args.preset}: long hauls routed vs on dedicated trips (> {args.max_haul_km:g} km), {args.seeds} seeds",
         ylabel="greedy validation cost, km (whole solution)",
         labels={"all": "policy routes every supplier", kinds[1]: f"dedicated trips beyond {args.max_haul_km:g} km"})
    summary: list[dict[str, Any]] = []
    for k in range(args.seeds):
        for kind in kinds:
            s: dict[str, Any] = {"kind": kind, "seed": k, **stability(run_rows(rows, kind, k), km)}
            s["val_km_with_trips_at_test"] = (score_with_trips(out / f"all-s{k}", val_full, limit) * km
                                             if kind == "all" else s["val_km_final"])
            summary.append(s)
    with (out / "haul_summary.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=SUMMARY)
        w.writeheader()
        w.writerows({c: (f"{v:.4f}" if isinstance(v, float) else v) for c, v in s.items()} for s in summary)
    print(f"\n{'run':<16}{'untrained':>11}{'final':>9}{'best':>9}{'rise tot':>10}{'rise max':>10}"
          f"{'adv std':>9}{'|g| max':>9}{'+trips@test':>13}  (km)")
    for s in summary:
        print(f"{s['kind'] + '-s' + str(s['seed']):<16}{s['val_km_untrained']:>11.1f}{s['val_km_final']:>9.1f}"
              f"{s['val_km_best']:>9.1f}{s['val_rise_total_km']:>10.1f}{s['val_rise_max_km']:>10.1f}"
              f"{s['advantage_std_km']:>9.1f}{s['grad_norm_max']:>9.2f}{s['val_km_with_trips_at_test']:>13.1f}")
    for kind in kinds:
        fin = [s["val_km_final"] for s in summary if s["kind"] == kind]
        sd = statistics.stdev(fin) if len(fin) > 1 else 0.0
        print(f"{kind}: final validation {statistics.fmean(fin):.1f} ± {sd:.1f} km over {len(fin)} seeds")
    print(f"wrote {out / 'haul.csv'}, {out / 'haul_summary.csv'} and {out / 'haul.png'} "
          f"in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
