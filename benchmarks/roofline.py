"""An upper bound on training throughput from this machine's matmul speed and the step's FLOPs.

    python -m benchmarks.roofline [--n 20] [--batch 512] [--threads 2]

Counts the floating-point operations of one REINFORCE step of the Attention Model at the given
size with `torch.utils.flop_counter.FlopCounterMode` (sampling decode, baseline greedy rollout,
teacher-forced evaluation, backward), measures the fp32 GEMM throughput this machine reaches on
the encoder's own matrix shapes, and prints instances/s if every FLOP ran at that speed: no real
implementation of the same model can train faster here.
"""

from __future__ import annotations

import argparse
import time

import torch
from torch.utils.flop_counter import FlopCounterMode

from common.config import load_config
from common.model.policy import AttentionModel
from common.vrp import generate


def gemm_rate(m: int, k: int, n: int, reps: int = 20) -> float:
    a, b = torch.randn(m, k), torch.randn(k, n)
    for _ in range(3):
        a @ b
    t = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * m * k * n * reps / (time.perf_counter() - t)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--batch", type=int, default=512)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg = load_config(f"kool-cvrp{args.n}")
    policy, baseline = AttentionModel(cfg).train(), AttentionModel(cfg).eval()
    inst = generate(cfg.problem, args.batch, 0)
    g = torch.Generator().manual_seed(0)
    counts = {}
    with FlopCounterMode(display=False) as fc:
        h = policy.encode(inst)
    counts["encoder forward (train)"] = fc.get_total_flops()
    with FlopCounterMode(display=False) as fc, torch.no_grad():
        roll = policy.decode(inst, "sample", g, h=h.detach())
    counts["sampling decode"] = fc.get_total_flops()
    with FlopCounterMode(display=False) as fc, torch.no_grad():
        baseline.decode(inst, "greedy")
    counts["baseline greedy rollout (encode + decode)"] = fc.get_total_flops()
    with FlopCounterMode(display=False) as fc:
        ll = policy.evaluate(inst, roll.actions, h=h)
        ll.mean().backward()
    counts["teacher-forced evaluation + backward (incl. encoder backward)"] = fc.get_total_flops()
    total = sum(counts.values())
    rows, d, ff = args.batch * (args.n + 1), cfg.model.embed_dim, cfg.model.ff_hidden
    rates = {f"[{rows}x{d}]@[{d}x{ff}]": gemm_rate(rows, d, ff), f"[{rows}x{ff}]@[{ff}x{d}]": gemm_rate(rows, ff, d),
             f"[{rows}x{d}]@[{d}x{d}]": gemm_rate(rows, d, d),
             "[2048x2048]@[2048x2048]": gemm_rate(2048, 2048, 2048, 5)}
    print(f"CVRP{args.n}, batch {args.batch}, d_h {d}, FF {ff}, {cfg.model.encoder_layers} layers, "
          f"{args.threads} threads")
    for k, v in counts.items():
        print(f"  {k:62s} {v / 1e9:7.2f} GFLOP")
    print(f"  {'total per step':62s} {total / 1e9:7.2f} GFLOP = {total / args.batch / 1e6:.1f} MFLOP per instance")
    for k, v in rates.items():
        print(f"  fp32 GEMM {k:30s} {v / 1e9:6.1f} GFLOP/s")
    peak = max(rates.values())
    print(f"bound: {args.batch * peak / total:.0f} training instances/s if every FLOP ran at the best GEMM rate "
          f"({peak / 1e9:.0f} GFLOP/s)")


if __name__ == "__main__":
    main()
