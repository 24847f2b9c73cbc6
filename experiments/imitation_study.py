"""Does imitating polished routes improve a CVRP policy's greedy route? (a study of issue 18)

    python -m experiments.imitation_study --checkpoint pretrained/general-cvrp
                                         [--instances 4096] [--batch 32] [--polish 0.2]
                                         [--lr 2e-5,4e-6] [--epochs 3] [--val 1000] [--workers 2]

Teacher data: `--instances` instances of the checkpoint's own training distribution (its preset,
sizes drawn per batch, a seed stream of their own: Stream.IMITATION), each solved by the policy's
augmented greedy (best of the 8 symmetries) and polished by PyVRP for `--polish` seconds from that
start (`common.vrp.reference.polish`, the better of the two kept). The polished routes become one
action sequence each in the order the policy itself prefers (`guided_actions`: at every depot
visit the policy enters the remaining route, at whichever end, its logits rate highest; given the
policy's own greedy routes this is exactly its greedy sequence). Then the policy is fine-tuned by
teacher forcing on those sequences (Adam, the mean negative log-likelihood per step, gradient
norm clipped at 1), its batch-norm statistics recalibrated after each epoch as the learner does,
and its mean greedy cost measured on the checkpoint's validation set (`learner.core.validation_set`;
`--val N`: N instances of it) before and after each epoch; each learning rate of `--lr` starts from
the checkpoint's weights on the same teacher data. Prints the table; writes nothing.
"""

from __future__ import annotations

import argparse
import math
import random
import statistics
import sys
import time
from multiprocessing import get_context

import torch

from common.machine import describe
from common.model.policy import AttentionModel, best_augmented, greedy_costs
from common.threads import set_threads
from common.vrp import generate, stream_seed
from common.vrp.env import Instances, VRPState
from common.vrp.reference import polish
from common.vrp.solution import actions_to_routes
from common.wire.protocol import Stream
from learner.checkpoint import policy_from_checkpoint
from learner.core import calibration_set, validation_set


@torch.no_grad()
def guided_actions(policy: AttentionModel, inst: Instances, routes: list[list[list[int]]]
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """(actions [B, T], costs [B]) visiting each instance's `routes` (customer lists) in the order
    and direction the policy prefers: at the depot, the unserved route whose first or last customer
    has the highest logit, entered there; inside a route, its next customer; at its end, the depot."""
    policy.eval()
    cache = policy.precompute(policy.encode(inst), inst)
    state = VRPState.initialize(inst)
    left = [[list(r) for r in rs] for rs in routes]
    plan: list[list[int]] = [[] for _ in routes]
    actions = []
    while not state.all_finished():
        feas = state.feasible()
        logits = policy.next_logits(cache, state, feas)
        a = torch.zeros(inst.batch_size, dtype=torch.long)
        for b, cur in enumerate(state.current.tolist()):
            if plan[b]:
                a[b] = plan[b].pop(0)
            elif cur != 0 or not left[b]:
                a[b] = 0
            else:
                ends = [(float(logits[b, r[0]]), i, False) for i, r in enumerate(left[b])]
                ends += [(float(logits[b, r[-1]]), i, True) for i, r in enumerate(left[b])]
                _, i, backwards = max(ends)
                route = left[b].pop(i)
                route = route[::-1] if backwards else route
                a[b], plan[b] = route[0], route[1:]
        if not bool(feas.gather(1, a[:, None]).all()):
            raise ValueError("the routes are not a feasible solution of their instance")
        actions.append(a)
        state = state.update(a)
    return torch.stack(actions, 1), state.cost()


def teacher_data(policy: AttentionModel, cfg, num: int, batch: int, seconds: float, seed: int, workers: int
                 ) -> tuple[list[tuple[Instances, torch.Tensor]], float, float]:
    """(batches of (instances, polished action sequences), mean augmented-greedy cost, mean polished cost)."""
    data, start_costs, polished_costs = [], [], []
    with get_context("spawn").Pool(workers) as pool:
        for k in range(max(1, num // batch)):
            inst = generate(cfg.problem, batch, stream_seed(seed, Stream.IMITATION, k))
            with torch.no_grad():
                start = best_augmented(policy.eval(), inst, 8)
            jobs = [(inst.locs[b].double().numpy(), inst.demand[b].long().numpy(), int(inst.capacity[b]), False, False,
                     [int(x) for x in start.actions[b].tolist()], seconds) for b in range(batch)]
            routes = [actions_to_routes(p.actions) for p in pool.starmap(polish, jobs)]
            acts, cost = guided_actions(policy, inst, routes)
            data.append((inst, acts))
            start_costs += start.cost.tolist()
            polished_costs += cost.tolist()
    return data, statistics.mean(start_costs), statistics.mean(polished_costs)


def fine_tune_epoch(policy: AttentionModel, opt: torch.optim.Optimizer, data: list[tuple[Instances, torch.Tensor]],
                    rng: random.Random) -> float:
    """One pass of teacher forcing over `data` (shuffled); the mean negative log-likelihood per step."""
    policy.train()
    order = list(range(len(data)))
    rng.shuffle(order)
    losses = []
    for j in order:
        inst, acts = data[j]
        loss = -(policy.evaluate(inst, acts) / acts.shape[1]).mean()
        value = float(loss.detach())
        if not math.isfinite(value):
            raise ValueError("a teacher sequence has zero probability under the policy (infeasible)")
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        opt.step()
        losses.append(value)
    return statistics.mean(losses)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--instances", type=int, default=4096)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--polish", type=float, default=0.2, help="PyVRP seconds per teacher instance")
    ap.add_argument("--lr", default="2e-5,4e-6", help="comma-separated learning rates, each run from the start")
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--val", type=int, default=0, help="validation instances (default: the run's train.val_size)")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--workers", type=int, default=2, help="processes polishing the teacher instances")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    try:
        rates = [float(x) for x in args.lr.split(",")]
    except ValueError:
        rates = []
    bad_rates = not rates or min(rates) <= 0 or not all(map(math.isfinite, rates))
    if (args.instances < 1 or args.batch < 1 or args.polish <= 0 or bad_rates or args.epochs < 1 or args.val < 0
            or args.workers < 1):
        print("imitation_study.py: --instances, --batch, --epochs and --workers must be >= 1, --polish > 0, "
              "--lr one or more rates > 0 (comma-separated), --val >= 0", file=sys.stderr)
        return 2
    set_threads(args.threads)
    policy, cfg, _ = policy_from_checkpoint(args.checkpoint)
    if cfg.problem.split:
        print("imitation_study.py: CVRP models only (the polish of split deliveries is not one route set)",
              file=sys.stderr)
        return 2
    val = validation_set(cfg, args.val or None)
    calib = calibration_set(cfg)

    def val_cost() -> float:
        return float(greedy_costs(policy, val).mean())

    print(f"imitation of polished routes: {args.checkpoint}; {describe()}")
    t0 = time.perf_counter()
    data, start_cost, polished_cost = teacher_data(policy, cfg, args.instances, args.batch, args.polish, args.seed,
                                                   args.workers)
    teach_s = time.perf_counter() - t0
    count = sum(inst.batch_size for inst, _ in data)
    print(f"teacher: {count} instances, augmented greedy {start_cost:.4f}, polished {args.polish:g} s "
          f"{polished_cost:.4f} "
          f"({100 * (polished_cost / start_cost - 1):+.2f} %), {teach_s:.0f} s")
    start = {k: v.clone() for k, v in policy.state_dict().items()}
    before = val_cost()
    print("| lr | epoch | NLL per step | validation greedy | vs the start | s |")
    print("| --- | --- | --- | --- | --- | --- |")
    print(f"| | start | | {before:.4f} | | |")
    for lr in rates:
        policy.load_state_dict(start)
        opt = torch.optim.Adam(policy.parameters(), lr=lr)
        rng = random.Random(args.seed)
        for epoch in range(args.epochs):
            t1 = time.perf_counter()
            nll = fine_tune_epoch(policy, opt, data, rng)
            policy.calibrate_norms(calib)
            cost = val_cost()
            print(f"| {lr:g} | {epoch} | {nll:.4f} | {cost:.4f} | {100 * (cost / before - 1):+.2f} % | "
                  f"{time.perf_counter() - t1:.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
