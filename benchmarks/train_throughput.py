"""Training and greedy-inference throughput of qroute's Attention Model on this machine.

Same work per batch as the timing recipe for rl4co 0.7.0's Attention Model, so the two can be run
back to back and compared:
per training batch, a greedy rollout of the frozen baseline policy (eval mode, no grad) plus one
REINFORCE step (sampling + log-likelihood + backward + grad clip 1.0 + Adam); inference is greedy
decoding of `--infer` instances in batches of `--infer-bs`. d_h 128, 3 layers, 8 heads, FF 512.

    python -m benchmarks.train_throughput --env cvrp --n 20 [--heads classical|quantum|both]
    python -m benchmarks.train_throughput --env cvrp --n 50 --memory   # peak RSS of training
    python -m benchmarks.train_throughput --env cvrp --n 20 --compile  # torch.compile'd decoder step
    python -m benchmarks.train_throughput --env cvrp --n 20 --encode both  # fused vs separate encode

Prints JSON lines; the last starts with RESULT.
"""

from __future__ import annotations

import argparse
import copy
import json
import resource
import statistics
import time

import torch

from common.config import load_config
from common.machine import describe, machine_info
from common.threads import set_threads
from common.vrp import generate
from learner.core import LearnerCore, update
from learner.sources import InProcessActor


def sync(device: torch.device) -> None:
    """Wait for the device's queued work (CUDA runs asynchronously), so the clock reads its time."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def bench(env: str, n: int, heads: str, bs: int, steps: int, warmup: int, infer: int, infer_bs: int, reps: int,
          skip_infer: bool, compile_decoder: bool = False, encode: str = "fused", precision: str = "fp32",
          device: str = "cpu") -> dict:
    over = ["model.classical_heads=0", "model.quantum_heads=8"] if heads == "quantum" else []
    over += [f"train.compile_decoder={compile_decoder}", f"train.batch_size={bs}", "train.lr=1e-4",
             f"train.precision={precision}", f"train.device={device}"]
    cfg = load_config(f"kool-{env}{n}", overrides=over)
    torch.manual_seed(1234)
    core = LearnerCore(cfg)
    policy, opt = core.policy, core.optimizer
    bl_policy = copy.deepcopy(policy).eval()
    actor = InProcessActor(cfg, fused=encode == "fused")
    res: dict = {"lib": "qroute", "env": env, "n": n, "heads": heads, "compile_decoder": compile_decoder,
                 "encode": encode, "precision": precision, "device": str(core.device),
                 "bf16": core.policy.amp_dtype is not None,
                 "threads": torch.get_num_threads(),
                 "torch": torch.__version__, "params": sum(p.numel() for p in policy.parameters())}
    t_bl, t_tr = [], []
    for i in range(warmup + steps):
        inst = generate(cfg.problem, bs, 1000 + i).to(core.device)
        t0 = time.perf_counter()
        with torch.inference_mode():
            bl = bl_policy.decode(inst, "greedy").cost
        sync(core.device)
        t1 = time.perf_counter()
        # the serial run's step: the in-process actor samples (its intake included: the batch's routes
        # replayed, costs checked), then the update (fused: on the actor's embeddings)
        r = actor.sample(core, inst, 1000 + i, t1)
        b = r.admitted.batch
        update(policy, opt, inst, b.actions, b.cost, bl, 1.0, h=r.h, traj=r.admitted.traj)
        sync(core.device)
        t2 = time.perf_counter()
        if i >= warmup:
            t_bl.append(t1 - t0)
            t_tr.append(t2 - t1)
    mb, mt = statistics.median(t_bl), statistics.median(t_tr)
    res.update(train_bs=bs, train_steps=steps, train_step_s_median=mt, bl_rollout_s_median=mb,
               train_incl_bl_inst_s=bs / (mt + mb), train_only_inst_s=bs / mt)
    if not skip_infer:
        policy.eval()
        data = generate(cfg.problem, infer, 99).to(core.device)
        times = []
        for r in range(reps + 1):
            t0 = time.perf_counter()
            with torch.inference_mode():
                for s in range(0, infer, infer_bs):
                    policy.decode(data.index(slice(s, s + infer_bs)), "greedy")
            sync(core.device)
            if r > 0:
                times.append(time.perf_counter() - t0)
        res.update(infer_n=infer, infer_bs=infer_bs, infer_s_median=statistics.median(times),
                   infer_inst_s=infer / statistics.median(times))
    res["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return res


def compare_encode(args: argparse.Namespace) -> int:
    """Fused vs separate encode of the serial step, in interleaved rounds on one machine."""
    times: dict[str, list[float]] = {"fused": [], "separate": []}
    for _ in range(args.rounds):
        for enc in ("fused", "separate"):
            r = bench(args.env, args.n, "classical", args.bs, args.steps, args.warmup, 0, args.infer_bs, 0, True,
                      args.compile, enc,
                      "fp32", args.device)
            print(json.dumps(r), flush=True)
            times[enc].append(r["train_step_s_median"])
    f, s = statistics.median(times["fused"]), statistics.median(times["separate"])
    print("RESULT " + json.dumps({"env": args.env, "n": args.n, "bs": args.bs, "fused_step_s": f, "separate_step_s": s,
                                  "separate_over_fused": s / f, "machine": machine_info()}), flush=True)
    return 0


def compare_precision(args: argparse.Namespace) -> int:
    """fp32 vs bf16 autocast, training and inference, in interleaved rounds on one machine."""
    runs: dict[str, list[dict]] = {"fp32": [], "bf16": []}
    for _ in range(args.rounds):
        for prec in ("fp32", "bf16"):
            r = bench(args.env, args.n, args.heads if args.heads != "both" else "classical", args.bs, args.steps,
                      args.warmup, args.infer,
                      args.infer_bs, args.reps, args.memory, args.compile, "fused", prec, args.device)
            print(json.dumps(r), flush=True)
            runs[prec].append(r)

    def med(prec: str, key: str) -> float:
        return statistics.median(r[key] for r in runs[prec])

    out = {"env": args.env, "n": args.n, "bs": args.bs, "heads": args.heads, "machine": machine_info(),
           **{f"{p}_train_inst_s": med(p, "train_incl_bl_inst_s") for p in runs},
           "bf16_over_fp32_train": med("bf16", "train_incl_bl_inst_s") / med("fp32", "train_incl_bl_inst_s")}
    if not args.memory:
        out.update({f"{p}_infer_inst_s": med(p, "infer_inst_s") for p in runs})
        out["bf16_over_fp32_infer"] = med("bf16", "infer_inst_s") / med("fp32", "infer_inst_s")
    print("RESULT " + json.dumps(out), flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="cvrp", choices=["cvrp", "sdvrp"])
    ap.add_argument("--n", type=int, default=20, choices=[20, 50, 100])
    ap.add_argument("--heads", default="classical", choices=["classical", "quantum", "both"])
    ap.add_argument("--bs", type=int, default=512)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--infer", type=int, default=10000)
    ap.add_argument("--infer-bs", type=int, default=1000)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--memory", action="store_true", help="training only; report peak RSS")
    ap.add_argument("--compile", action="store_true",
                    help="train.compile_decoder: torch.compile the decoder step (compilation falls in the warm-up)")
    ap.add_argument("--encode", default="fused", choices=["fused", "separate", "both"],
                    help="fused: the serial step encodes once (the in-process actor hands its embeddings to the "
                         "update); separate: sampling and the update encode each (as for an actor's batch); "
                         "both: interleaved rounds of each, compared")
    ap.add_argument("--rounds", type=int, default=2, help="with --encode both or --precision both: interleaved rounds")
    ap.add_argument("--device", default="cpu", help="train.device: cpu, cuda, cuda:N, mps or auto")
    ap.add_argument("--precision", default="fp32", choices=["fp32", "bf16", "auto", "both"],
                    help="train.precision; both: interleaved rounds of fp32 and bf16, compared")
    args = ap.parse_args(argv)
    set_threads(args.threads)
    print(describe(), flush=True)
    if args.encode == "both":
        return compare_encode(args)
    if args.precision == "both":
        return compare_precision(args)
    kinds = ["classical", "quantum"] if args.heads == "both" else [args.heads]
    results = []
    for k in kinds:
        r = bench(args.env, args.n, k, args.bs, args.steps, args.warmup, args.infer, args.infer_bs, args.reps,
                  args.memory, args.compile, args.encode,
                  args.precision, args.device)
        print(json.dumps(r), flush=True)
        results.append(r)
    out = results[-1] if len(results) == 1 else {
        "classical": results[0], "quantum": results[1],
        "quantum_over_classical_train_time": results[0]["train_incl_bl_inst_s"] / results[1]["train_incl_bl_inst_s"],
        "quantum_over_classical_infer_time": (results[0]["infer_inst_s"] / results[1]["infer_inst_s"]
                                              if not args.memory else None),
    }
    print("RESULT " + json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
