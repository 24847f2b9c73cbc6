"""The learner intake's cost: what checking a rollout batch adds to the learner's time.

Per batch (kool-cvrp20 model, d_h 128, 3 layers; CVRP20, batch 512 by default), timed separately
on one genuine sealed batch: the intake (`Intake.admit`: tag check, decoding, the instances
regenerated from the data seed, the routes replayed through the env, costs compared, the
baseline episodes' routes replayed and checked to be the frozen baseline policy's greedy choices in
one teacher-forced pass) and the
update that follows (`LearnerCore.update`: teacher-forced log-likelihood with the intake's replay,
backward, clip, Adam). The update no longer replays the routes itself, so the intake's *net* cost
is its time minus that replay. Also the serial step with and without the intake, and the
baseline check against its alternative, the learner rolling the baseline out itself (greedy
decode of the batch, step by step), and the distributed source's recompute of a lagged batch's
behaviour log-likelihood under the weights it published as the batch's version
(`PublishedPolicies`: one teacher-forced pass without gradients, instead of the actor's claim).

    python -m benchmarks.intake_cost [--n 20] [--batch 512] [--reps 10] [--threads 2]

Prints the machine, then JSON lines; the last starts with RESULT.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from common.config import load_config
from common.machine import describe, machine_info
from common.threads import set_threads
from common.vrp import replay
from common.vrp.generate import actor_data_seed, training_batch
from common.wire import keys
from common.wire.auth import RunAuth
from common.wire.messages import RolloutBatch
from learner.core import AdmittedBatch, LearnerCore, update
from learner.distributed import PublishedPolicies
from learner.intake import Intake
from learner.sources import InProcessActor


def _median(f, reps: int) -> float:
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        f()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--batch", type=int, default=512)
    ap.add_argument("--reps", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    set_threads(args.threads)
    print(describe())
    cfg = load_config(f"kool-cvrp{args.n}", overrides=[f"train.batch_size={args.batch}", "train.val_size=64",
                                                     "train.ttest_size=64", "train.warmup_epochs=0"])
    core = LearnerCore(cfg)
    auth = RunAuth(bytes(range(32)))
    intake = Intake(cfg, auth, baseline=core.baseline_ref)
    core.begin_epoch()
    policy = core.policy
    key = keys.rollouts("bench", "a0")
    seed = actor_data_seed(cfg.train.seed, "a0", 1, 0)  # the seed the intake requires of a0's batch 0
    inst = training_batch(cfg, seed)
    with torch.no_grad():
        roll = policy.train().decode(inst, "sample", torch.Generator().manual_seed(0))
        frozen = core.baseline.frozen_policy()
        assert frozen is not None
        bl = frozen.decode(inst, "greedy")  # as an actor sends it: no rollout at the learner
    policy.train()
    batch = RolloutBatch("a0", 1, 0, 0, core.baseline.updates, inst, roll.actions, roll.cost, roll.log_likelihood,
                         bl.cost, seed, bl.actions)
    payload = auth.for_identity("a0").seal(key, batch.encode())  # as actor a0 seals it, with its own key

    def admit():
        intake.seen.clear()
        intake._recent.clear()  # the same payload again: not a replay here
        v = intake.admit(payload, key, core.version)
        assert v.outcome == "accepted", v.outcome
        assert v.admitted is not None and v.admitted.batch.baseline_cost is not None  # verified, kept
        return v

    admit()
    intake.verify_s, intake.verified_baselines = 0.0, 0
    intake_s = _median(admit, args.reps)
    verify_s = intake.verify_s / intake.verified_baselines
    rollout_s = _median(lambda: core.baseline.episode_costs(inst, seed), args.reps)
    replay_s = _median(lambda: replay(inst, roll.actions), args.reps)
    v = admit()

    def apply():
        core.version = 0
        core.update(AdmittedBatch(v.admitted, 0.0))

    apply()
    update_s = _median(apply, args.reps)
    published = PublishedPolicies(cfg.train.max_policy_lag)
    published.record(0, policy)
    behaviour_s = _median(lambda: published.log_likelihood(0, inst, batch.actions, v.admitted.traj), args.reps)
    # the serial step (the in-process actor's fused encode and sample, then the update), with and
    # without the intake
    actor = InProcessActor(cfg)
    opt, gen = core.optimizer, torch.Generator().manual_seed(0)
    bl = torch.zeros(args.batch)

    def with_intake() -> None:
        r = actor.sample(core, inst, seed, 0.0)
        b = r.admitted.batch
        update(policy, opt, inst, b.actions, b.cost, bl, 1.0, h=r.h, traj=r.admitted.traj)

    def without_intake() -> None:
        h = policy.encode(inst)
        with torch.no_grad():
            out = policy.decode(inst, "sample", gen, h=h.detach())
        update(policy, opt, inst, out.actions, out.cost, bl, 1.0, h=h)

    with_t, without_t = [], []
    for _ in range(args.reps):  # interleaved, so that drift in the machine's speed hits both alike
        with_t.append(_median(with_intake, 1))
        without_t.append(_median(without_intake, 1))
    serial_with, serial_without = statistics.median(with_t), statistics.median(without_t)
    res = {"n": args.n, "batch": args.batch, "payload_bytes": len(payload), "intake_ms": 1e3 * intake_s,
           "replay_ms": 1e3 * replay_s, "update_ms": 1e3 * update_s,
           "baseline_verify_ms": 1e3 * verify_s, "baseline_rollout_ms": 1e3 * rollout_s,
           "verify_vs_rollout": verify_s / rollout_s, "behaviour_ll_ms": 1e3 * behaviour_s,
           "behaviour_ll_vs_update": behaviour_s / update_s,
           "intake_share_of_learner": intake_s / (intake_s + update_s),
           "net_intake_share": (intake_s - replay_s) / (intake_s + update_s),
           "serial_step_ms_with_intake": 1e3 * serial_with, "serial_step_ms_without": 1e3 * serial_without,
           "serial_overhead": serial_with / serial_without - 1, "machine": machine_info()}
    print("RESULT " + json.dumps(res))


if __name__ == "__main__":
    main()
