"""Training and greedy-inference throughput of qroute's Attention Model on this machine.

Same work as ../shared/peers/bench_rl4co.py, so the two can be run back to back and compared:
per training batch, a greedy rollout of the frozen baseline policy (eval mode, no grad) plus one
REINFORCE step (sampling + log-likelihood + backward + grad clip 1.0 + Adam); inference is greedy
decoding of `--infer` instances in batches of `--infer-bs`. d_h 128, 3 layers, 8 heads, FF 512.

    python benchmarks/train_throughput.py --env cvrp --n 20 [--heads classical|quantum|both]
    python benchmarks/train_throughput.py --env cvrp --n 50 --memory   # peak RSS of training
    python benchmarks/train_throughput.py --env cvrp --n 20 --compile  # torch.compile'd decoder step

Prints JSON lines; the last starts with RESULT.
"""

from __future__ import annotations

import argparse
import copy
import json
import resource
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import torch  # noqa: E402

from common.config import load_config  # noqa: E402
from common.model.policy import AttentionModel  # noqa: E402
from common.threads import set_threads  # noqa: E402
from common.vrp import generate  # noqa: E402
from learner.intake import Intake  # noqa: E402
from learner.trainer import reinforce_step  # noqa: E402


def bench(env: str, n: int, heads: str, bs: int, steps: int, warmup: int, infer: int, infer_bs: int, reps: int,
          skip_infer: bool, compile_decoder: bool = False) -> dict:
    over = ["model.classical_heads=0", "model.quantum_heads=8"] if heads == "quantum" else []
    over.append(f"train.compile_decoder={compile_decoder}")
    cfg = load_config(f"kool-{env}{n}", overrides=over)
    torch.manual_seed(1234)
    policy = AttentionModel(cfg)
    bl_policy = copy.deepcopy(policy).eval()
    opt = torch.optim.Adam(policy.parameters(), lr=1e-4)
    gen = torch.Generator().manual_seed(0)
    intake = Intake(load_config(f"kool-{env}{n}", overrides=[*over, f"train.batch_size={bs}"]))
    res: dict = {"lib": "qroute", "env": env, "n": n, "heads": heads, "compile_decoder": compile_decoder,
                 "threads": torch.get_num_threads(),
                 "torch": torch.__version__, "params": sum(p.numel() for p in policy.parameters())}
    t_bl, t_tr = [], []
    for i in range(warmup + steps):
        inst = generate(cfg.problem, bs, 1000 + i)
        t0 = time.perf_counter()
        with torch.inference_mode():
            bl = bl_policy.decode(inst, "greedy").cost
        t1 = time.perf_counter()
        # the trainer's own step, its intake included (the batch's routes replayed, costs checked)
        reinforce_step(policy, opt, inst, lambda _inst, _cost, bl=bl: bl, gen, 1.0, intake, 1000 + i)
        t2 = time.perf_counter()
        if i >= warmup:
            t_bl.append(t1 - t0)
            t_tr.append(t2 - t1)
    mb, mt = statistics.median(t_bl), statistics.median(t_tr)
    res.update(train_bs=bs, train_steps=steps, train_step_s_median=mt, bl_rollout_s_median=mb,
               train_incl_bl_inst_s=bs / (mt + mb), train_only_inst_s=bs / mt)
    if not skip_infer:
        policy.eval()
        data = generate(cfg.problem, infer, 99)
        times = []
        for r in range(reps + 1):
            t0 = time.perf_counter()
            with torch.inference_mode():
                for s in range(0, infer, infer_bs):
                    policy.decode(data.index(slice(s, s + infer_bs)), "greedy")
            if r > 0:
                times.append(time.perf_counter() - t0)
        res.update(infer_n=infer, infer_bs=infer_bs, infer_s_median=statistics.median(times),
                   infer_inst_s=infer / statistics.median(times))
    res["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return res


def main() -> int:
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
    a = ap.parse_args()
    set_threads(a.threads)
    kinds = ["classical", "quantum"] if a.heads == "both" else [a.heads]
    results = []
    for k in kinds:
        r = bench(a.env, a.n, k, a.bs, a.steps, a.warmup, a.infer, a.infer_bs, a.reps, a.memory, a.compile)
        print(json.dumps(r), flush=True)
        results.append(r)
    out = results[-1] if len(results) == 1 else {
        "classical": results[0], "quantum": results[1],
        "quantum_over_classical_train_time": results[0]["train_incl_bl_inst_s"] / results[1]["train_incl_bl_inst_s"],
        "quantum_over_classical_infer_time": (results[0]["infer_inst_s"] / results[1]["infer_inst_s"]
                                              if not a.memory else None),
    }
    print("RESULT " + json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
