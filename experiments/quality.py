"""Route quality against Kool et al.'s published CVRP20 / SDVRP20 numbers and against PyVRP.

    python -m experiments.quality [--cvrp RUN] [--sdvrp RUN] [--epochs 8 --batches 80]
                                 [--test-size 10000] [--samples 1280 --sample-size 100]
                                 [--pyvrp 100 --pyvrp-time 1] [--compile]

For each problem a `kool-{cvrp,sdvrp}20` model: the given run (folder or checkpoint), or one
trained here with the stated budget (`--epochs` x `--batches` x 512 episodes, lr `--lr`; Kool et
al. train 100 x 2500 x 512 at lr 1e-4, so this budget is 1/390 of theirs; default lr 1e-3 for
CVRP, 3e-4 for SDVRP). Test instances are
drawn from the same distribution as Kool's test sets (n = 20, depot and customers uniform in the
unit square, demand uniform 1..9, capacity 30) with our own generator and seed: the same
distribution, not the same 10,000 instances. Costs are unrounded unit-square tour lengths, like
the published ones.

Reported: greedy on `--test-size` instances; best of `--samples` sampled routes on the first
`--sample-size`; PyVRP (hybrid genetic search, `--pyvrp-time` s each) on the first `--pyvrp`
instances with the model's greedy and sampled costs on exactly those instances beside it. With
demands <= capacity PyVRP needs no pre-split, so for SDVRP its cost is that of the best
no-split solution it finds (an upper bound on the SDVRP optimum). Prints a table and writes
`--out`/quality.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time
from pathlib import Path

import torch

from common.config import load_config
from common.threads import set_threads
from common.vrp import generate, stream_seed
from common.vrp.reference import solve_pyvrp
from common.wire.protocol import Stream

# Kool, van Hoof & Welling (2019), Table 1: AM greedy and AM sampling (1280), n = 20.
PUBLISHED = {"cvrp": {"greedy": 6.40, "sampling": 6.25}, "sdvrp": {"greedy": 6.39, "sampling": 6.25}}
TEST_TAG = Stream.TEST  # seed-stream tag of this benchmark's test instances
# Learning rates for the short budget (Kool et al.: 1e-4 for 128 M episodes); SDVRP at 1e-3
# degraded in its last epoch here (docs/quality_sdvrp20_lr1e-3.json).
DEFAULT_LR = {"cvrp": 1e-3, "sdvrp": 3e-4}


def train(kind: str, epochs: int, batches: int, lr: float, runs_dir: Path, compile_decoder: bool) -> Path:
    from learner.trainer import Trainer

    cfg = load_config(f"kool-{kind}20", overrides=[f"train.epochs={epochs}", f"train.batches_per_epoch={batches}",
                                                   f"train.lr={lr}", f"train.compile_decoder={compile_decoder}"])
    run = runs_dir / f"quality-{kind}20-e{epochs}x{batches}-lr{lr:g}"
    if run.exists():
        raise SystemExit(f"{run} exists: pass it with --{kind} to measure it, or remove it to train again")
    print(f"training {run} ({epochs} x {batches} x {cfg.train.batch_size} episodes, lr {lr:g})", flush=True)
    Trainer(cfg, run, progress=False).run()
    return run


@torch.no_grad()
def measure(kind: str, run: Path, test_size: int, samples: int, sample_size: int, n_pyvrp: int,
            pyvrp_time: float, compile_decoder: bool = False) -> dict:
    from learner.checkpoint import policy_from_checkpoint

    policy, cfg, state = policy_from_checkpoint(run, compile_decoder=compile_decoder)
    if cfg.problem.num_customers != 20 or cfg.problem.kind != kind:
        raise SystemExit(f"{run}: a {cfg.problem.kind}{cfg.problem.num_customers} model, expected {kind}20")
    test_cfg = load_config(f"kool-{kind}20").problem
    test = generate(test_cfg, test_size, stream_seed(0, TEST_TAG, 0 if kind == "cvrp" else 1))
    t0 = time.perf_counter()
    greedy = torch.cat([policy.decode(test.index(slice(i, i + 1000)), "greedy").cost
                        for i in range(0, test_size, 1000)])
    t_greedy = time.perf_counter() - t0
    k = min(sample_size, test_size)
    t0 = time.perf_counter()
    gen = torch.Generator().manual_seed(1)
    sampled = torch.cat([policy.best_of(test.index(slice(i, i + 10)), samples, gen).cost for i in range(0, k, 10)])
    t_sample = time.perf_counter() - t0
    trained = state["epoch"] * cfg.train.batches_per_epoch * cfg.train.batch_size
    out = {"run": str(run), "episodes_trained": trained, "lr": cfg.train.lr, "test_size": test_size,
           "greedy": float(greedy.mean()), "greedy_s_per_1000": 1000 * t_greedy / test_size,
           "samples": samples, "sample_size": k, "sampling": float(sampled.mean()),
           "sampling_s_per_instance": t_sample / k,
           "published": PUBLISHED[kind]}
    m = min(n_pyvrp, test_size)
    if m:
        ref = []
        for i in range(m):
            r = solve_pyvrp(test.locs[i].double().numpy(), test.demand[i].long().numpy(), int(test.capacity[i]),
                            split=False, round_distances=False, time_limit=pyvrp_time, seed=0)
            ref.append(r.cost)
        pv = statistics.fmean(ref)
        out["pyvrp"] = {"instances": m, "time_limit_s": pyvrp_time, "cost": pv,
                        "greedy_same": float(greedy[:m].mean()),
                        "greedy_gap_pct": 100 * statistics.fmean(float(g) / r - 1 for g, r in zip(greedy[:m], ref))}
        ks = min(m, k)
        out["pyvrp"]["sampling_same"] = float(sampled[:ks].mean())
        out["pyvrp"]["sampling_gap_pct"] = 100 * statistics.fmean(float(s) / r - 1
                                                                  for s, r in zip(sampled[:ks], ref[:ks]))
        out["pyvrp"]["sampling_instances"] = ks
    return out


def report(kind: str, r: dict) -> None:
    pub = r["published"]
    print(f"\n{kind.upper()}20  model {r['run']} ({r['episodes_trained']:,} episodes, lr {r['lr']:g}; "
          f"Kool et al.: 128,000,000 at 1e-4)")
    print(f"  greedy   on {r['test_size']:>6} instances: {r['greedy']:.3f}   published {pub['greedy']:.2f}   "
          f"gap {100 * (r['greedy'] / pub['greedy'] - 1):+.1f} %   ({r['greedy_s_per_1000']:.2f} s / 1000)")
    print(f"  best of {r['samples']} on {r['sample_size']:>4} instances: {r['sampling']:.3f}   published "
          f"{pub['sampling']:.2f}   gap {100 * (r['sampling'] / pub['sampling'] - 1):+.1f} %   "
          f"({r['sampling_s_per_instance']:.2f} s / instance)")
    if "pyvrp" in r:
        p = r["pyvrp"]
        print(f"  PyVRP {p['time_limit_s']:g} s on the first {p['instances']}: {p['cost']:.3f}; model greedy "
              f"{p['greedy_same']:.3f} ({p['greedy_gap_pct']:+.1f} %), best of {r['samples']} on the first "
              f"{p['sampling_instances']}: {p['sampling_same']:.3f} ({p['sampling_gap_pct']:+.1f} %)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cvrp", default=None, help="a kool-cvrp20 run folder or checkpoint (default: train one)")
    ap.add_argument("--sdvrp", default=None, help="a kool-sdvrp20 run folder or checkpoint (default: train one)")
    ap.add_argument("--problems", default="cvrp,sdvrp")
    ap.add_argument("--epochs", type=int, default=8)
    ap.add_argument("--batches", type=int, default=80)
    ap.add_argument("--lr", type=float, default=None, help="training lr (default: 1e-3 CVRP, 3e-4 SDVRP)")
    ap.add_argument("--test-size", type=int, default=10000)
    ap.add_argument("--samples", type=int, default=1280)
    ap.add_argument("--sample-size", type=int, default=100)
    ap.add_argument("--pyvrp", type=int, default=100)
    ap.add_argument("--pyvrp-time", type=float, default=1.0)
    ap.add_argument("--runs-dir", default="runs")
    ap.add_argument("--out", default="runs/quality")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--compile", action="store_true", help="train.compile_decoder for training and decoding")
    args = ap.parse_args(argv)
    set_threads(args.threads)
    if min(args.test_size, args.samples, args.sample_size) < 1 or args.pyvrp < 0:
        raise SystemExit("--test-size, --samples and --sample-size must be >= 1, --pyvrp >= 0")
    results = {}
    for kind in args.problems.split(","):
        if kind not in PUBLISHED:
            raise SystemExit(f"--problems: unknown {kind!r} (cvrp, sdvrp)")
        given = getattr(args, kind)
        lr = DEFAULT_LR[kind] if args.lr is None else args.lr
        run = Path(given) if given else train(kind, args.epochs, args.batches, lr, Path(args.runs_dir), args.compile)
        results[kind] = measure(kind, run, args.test_size, args.samples, args.sample_size, args.pyvrp,
                                args.pyvrp_time, args.compile)
        report(kind, results[kind])
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    meta = {"torch": torch.__version__, "threads": torch.get_num_threads(), **dataclasses.asdict(
        load_config("kool-cvrp20").problem)}
    (out / "quality.json").write_text(json.dumps({"meta": meta, "results": results}, indent=2) + "\n")
    print(f"\nwrote {out / 'quality.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
