"""Chaos: a distributed run with a router, 2 actors and the QPU gateway under a fault at random
intervals, then what was counted, lost, left behind and learned, against an undisturbed run.

    python -m benchmarks.chaos [--minutes 3] [--every 30] [--seed 0] [--epochs 8] [--batches 40]

The roles are the launcher's own plan (supervision/fleet.py `plan_run`: the run secret to the
learner alone, each actor its own key, the gateway its service's secret; a router that every role
joins in client mode), but each role reaches the router through its own fault relay
(supervision/link_faults.py), so a partition or a delay hits one role. The harness tends the
children as launch.local does (a child that exits is started again; an actor as a new incarnation)
and resumes a killed learner from its newest checkpoint (`--resume`).

Faults, one every `--every` seconds (drawn with `--seed`): kill -9 of a role (the learner, an
actor, the gateway, the router), SIGSTOP of a role for 20 s, a partition of one role's link for
20 s, the learner's link delayed by 2 s for 30 s, or a full disk for the learner's next write of a
checkpoint, its digest, metrics.csv or its stats (tests/faults/sitecustomize.py on the learner's
path: that write finds ENOSPC, as `write_atomic` does when the disk fills; the learner keeps
training and its next epoch end writes again). The run is a small `paper` model (quantum heads on
the gateway's exact backend); `--train-seed` sets its seed (the same for the undisturbed run).

`--undisturbed-only` runs the undisturbed run alone (for a spread of seeds to judge a soak by).
Faults come for `--minutes`; then the run goes on undisturbed to its end (at most `--tail-minutes`, 15 by default),
so that its final validation cost compares with the undisturbed run's at the same budget. It prints
the faults, the learner's lives and resumes, the last life's counters (accepted, rejected by
reason, duplicates refused, stale), the batches in the metrics rows against the checkpoint's
version (one batch per update, across the learner's lives), the processes and temp files left
behind, each role's memory over time (first, peak, last RSS, each minute's; the settled figure at
ten minutes, or at a quarter of a shorter run, and the peak after it), and the final validation
cost against the same run undisturbed (same seed and budget, through the same harness without
faults). A batch lost in a partition and resent is counted once (a replay the learner had is
refused as a duplicate); the updates a learner killed after its last checkpoint had made are lost
with it and made again from newer batches after the resume (the learner's history is its
checkpoint's). Whether a batch was trained on twice across two learner lives is not in the
learner's records beyond its seen-set (persisted in the checkpoint since 2026-12-22), so it is not
counted here. """

from __future__ import annotations

import argparse
import json
import math
import os
import random
import signal
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from common.machine import describe
from common.wire.session import free_port
from supervision.children import Child, pids_matching, wait_port
from supervision.fleet import FleetOptions, plan_run
from supervision.link_faults import FaultyLink
from supervision.training_run import RunRequest
from supervision.watch import Plan

QUANTUM = ["model.embed_dim=16", "model.ff_hidden=32", "model.encoder_layers=1", "model.classical_heads=0",
           "model.quantum_heads=2", "model.decoder_heads=2", "train.val_size=128", "train.ttest_size=128",
           "train.batch_size=16"]
FAULTS = ("kill", "stop", "partition", "delay", "disk")
INTERRUPTED: list[int] = []  # the signal that asked the harness to stop (SIGINT, SIGTERM)


def on_stop_signal(signum: int, _frame: Any) -> None:
    INTERRUPTED.append(signum)


SETTLED_S = 600.0  # memory is judged flat from ten minutes on (or a quarter of a shorter run)
FAULT_HOOK = Path(__file__).resolve().parent.parent / "tests" / "faults"


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


class Chaos:
    def __init__(self, runs: Path, run_id: str, epochs: int, batches: int, train_seed: int = 1234) -> None:
        self.run_id, self.run_dir = run_id, runs / run_id
        overrides = (*QUANTUM, f"train.epochs={epochs}", f"train.batches_per_epoch={batches}",
                     f"train.seed={train_seed}")
        self.req = RunRequest(runs, run_id, preset="paper", overrides=overrides)
        port = free_port()
        self.fleet = FleetOptions(2, threads=1, port=port, gateway=True, router=True,
                                  gateway_args=("--backend", "exact"), actor_args=("--learner-timeout", "600"))
        self.plan: Plan = plan_run(self.req, self.fleet, ["--rerun", "none"], run_id, self.run_dir)
        self.links: dict[str, FaultyLink] = {}
        for c in self.roles():
            if c is self.plan.router:
                continue
            link = self.links[c.name] = FaultyLink(port).start()
            c.argv = [link.endpoint if a == self.plan.endpoint else a for a in c.argv]
        # the full-disk hook on the learner's path: a flag file the harness creates, the learner's
        # next write consumes; each write it failed is logged as "full:NAME#K"
        self.full_flag, self.write_log = runs / f"{run_id}.full", runs / f"{run_id}.writes"
        # the repository first: the hook imports the learner's modules before `-m` puts the working
        # folder on the path, and an installed copy of qroute elsewhere must not answer them
        hook_path = os.pathsep.join(filter(None, (str(FAULT_HOOK.parent.parent), str(FAULT_HOOK),
                                                  os.environ.get("PYTHONPATH"))))
        self.plan.learner.env.update({"PYTHONPATH": hook_path, "QROUTE_FULL_FLAG": str(self.full_flag),
                                      "QROUTE_WRITE_LOG": str(self.write_log)})
        self.lives, self.resumes = 1, 0
        self.fresh_argv = list(self.plan.learner.argv)
        self.deck: list[str] = []
        self.script: list[str] = []  # KIND:ROLE faults to apply first, in order
        self.finished = False
        self.memory: dict[str, list[tuple[float, float]]] = {}
        self.events: list[str] = []
        self.t0 = time.monotonic()

    def roles(self) -> list[Child]:
        return [c for c in (self.plan.router, self.plan.learner, self.plan.gateway, *self.plan.actors) if c]

    def start(self) -> None:
        assert self.plan.router is not None
        self.plan.router.start()
        if not wait_port(self.plan.port, 60.0, self.plan.router):
            raise SystemExit("chaos: the router did not start")
        for c in self.roles()[1:]:
            c.start()

    def say(self, what: str) -> None:
        line = f"{time.monotonic() - self.t0:6.0f} s  {what}"
        self.events.append(line)
        print(line, flush=True)

    def tend(self) -> bool:
        """Restart what exited; the learner's clean exit (its epochs done) ends the run: False."""
        learner = self.plan.learner
        code = learner.poll()
        if code == 0:
            return False
        if code is not None:
            from learner.checkpoint import checkpoint_files

            self.lives += 1
            if checkpoint_files(self.run_dir / "checkpoints"):
                self.resumes += 1
                self.say(f"the learner exited with {code}: resumed from its checkpoint (life {self.lives})")
                learner.argv = self._resume_argv(self.fresh_argv)
            else:  # killed before its first checkpoint: nothing to resume, a fresh start
                self.say(f"the learner exited with {code} before its first checkpoint: started afresh "
                         f"(life {self.lives})")
                learner.argv = list(self.fresh_argv)
            learner.start()
        for c in self.roles():
            code = c.poll() if c is not learner else None
            if code is not None and (code != 0 or c is self.plan.router):  # an actor's 0: the learner's final word
                self.say(f"{c.name} exited with {code}: started again")
                c.start()
        return True

    def _resume_argv(self, argv: list[str]) -> list[str]:
        if "--resume" in argv:
            return argv
        out, skip = [], False
        for a in argv:
            if skip:
                skip = False
                continue
            if a in ("--preset", "--set", "--config"):
                skip = True
                continue
            out.append(a)
        return [*out, "--resume"]

    def sample_memory(self) -> None:
        now = time.monotonic() - self.t0
        for c in self.roles():
            if c.running:
                mb = rss_mb(c.pid)
                if mb is not None:
                    self.memory.setdefault(c.name, []).append((now, mb))

    def fault(self, rng: random.Random) -> None:
        target = None
        if self.script:
            kind, _, target = self.script.pop(0).partition(":")
        else:
            if not self.deck:  # every kind once per round, in a shuffled order
                self.deck = rng.sample(FAULTS, len(FAULTS))
            kind = self.deck.pop()
        if kind == "delay":
            self.links["learner"].delay(2.0)
            self.say("the learner's link delayed by 2 s for 30 s")
            self.later.append((time.monotonic() + 30, lambda: self.links["learner"].heal()))
            return
        if kind == "disk":
            self.full_flag.touch()
            self.say("the disk full for the learner's next write")
            return
        fit = [c for c in self.roles() if c.running and (kind != "partition" or c.name in self.links)]
        victim = next((c for c in fit if c.name == target), None) if target else rng.choice(fit)
        if victim is None:
            self.say(f"{kind}: {target} is not running, skipped")
            return
        if kind == "kill":
            os.kill(victim.pid, signal.SIGKILL)
            self.say(f"kill -9 {victim.name}")
        elif kind == "stop":
            os.kill(victim.pid, signal.SIGSTOP)
            self.say(f"SIGSTOP {victim.name} for 20 s")
            pid = victim.pid
            self.later.append((time.monotonic() + 20, lambda: os.kill(pid, signal.SIGCONT)))
        else:
            link = self.links[victim.name]
            link.cut()
            self.say(f"{victim.name}'s link cut for 20 s")
            self.later.append((time.monotonic() + 20, link.heal))

    def run(self, minutes: float, every: float, seed: int, faults: bool, cap_minutes: float) -> None:
        """Faults for `minutes` (none when not `faults`), then the run to its end undisturbed, at
        most `cap_minutes` in all."""
        rng = random.Random(seed)
        self.later: list[tuple[float, Any]] = []
        self.start()
        chaos_end, end = self.t0 + 60 * minutes, self.t0 + 60 * cap_minutes
        next_fault = self.t0 + every
        next_sample = self.t0
        while time.monotonic() < end and not INTERRUPTED:
            now = time.monotonic()
            for due, act in [x for x in self.later if x[0] <= now]:
                self.later.remove((due, act))
                try:
                    act()
                except OSError:
                    pass
            if not self.tend():
                self.say("the learner finished its epochs")
                self.finished = True
                break
            if faults and now >= next_fault and now < chaos_end:
                self.fault(rng)
                next_fault = now + every
            if now >= next_sample:
                self.sample_memory()
                next_sample = now + 5.0
            time.sleep(0.2)
        else:
            self.say("interrupted: stopping the run" if INTERRUPTED else "time is up: stopping the run")
        for _, act in self.later:  # every fault undone before the stop
            try:
                act()
            except OSError:
                pass
        self.stop()

    def stop(self) -> None:
        from supervision.children import stop_all

        if self.plan.learner.running:
            self.plan.learner.stop(timeout=120.0)
        stop_all([c for c in self.roles() if c is not self.plan.learner and c is not self.plan.router], timeout=10.0)
        if self.plan.router is not None:
            stop_all([self.plan.router], timeout=10.0)
        for link in self.links.values():
            link.close()

    def report(self) -> dict[str, Any]:
        from learner.checkpoint import load_checkpoint
        from learner.runfiles import read_metrics

        stats = json.loads((self.run_dir / "learner_stats.json").read_text())
        state = load_checkpoint(self.run_dir)
        rows = read_metrics(self.run_dir / "metrics.csv")
        accepted_rows = sum(int(float(r["accepted_batches"])) for r in rows)
        time.sleep(1.0)
        left = [p for p in pids_matching(f"--run-id {self.run_id}") if p != os.getpid()]
        temps = [str(p) for p in self.run_dir.rglob("*.tmp")]
        writes = self.write_log.read_text().split() if self.write_log.exists() else []
        self.full_flag.unlink(missing_ok=True)  # a disk fault the learner never met (it had no write left)
        memory = {}
        for name, series in self.memory.items():
            # settled: at ten minutes, or at a quarter of a shorter run; each minute's last sample
            at = min(SETTLED_S, series[-1][0] / 4)
            settled = [mb for t, mb in series if t >= at]
            minutes = {int(t // 60): mb for t, mb in series}
            memory[name] = {"first_mb": series[0][1], "settled_at_s": round(at), "settled_mb": settled[0],
                            "peak_after_settled_mb": max(settled), "peak_mb": max(mb for _, mb in series),
                            "last_mb": series[-1][1], "per_minute_mb": [round(minutes[m]) for m in sorted(minutes)]}
        return {"finished": self.finished, "faults": self.events, "epochs": len(rows),
                "version": int(state["version"]), "accepted_in_rows": accepted_rows,
                "last_life": {k: stats.get(k) for k in ("accepted", "duplicates", "dropped_stale", "rejected",
                                                        "skipped_steps", "overflow")},
                "lives": self.lives, "resumes": self.resumes,
                "disk_full_writes": [w[5:] for w in writes if w.startswith("full:")],
                "val_cost": float(rows[-1]["val_cost"]) if rows else None,
                "curve": [{k: _number(r.get(k, "")) for k in CURVE} for r in rows],
                "processes_left": left, "temp_files_left": temps, "memory": memory}


CURVE = ("epoch", "version", "val_cost", "cost", "baseline_updates", "policy_lag", "importance", "dropped_batches",
         "grad_norm_max", "epoch_s")
"""The metrics columns each epoch of a run keeps in the report (the run's folder is removed): where
a disturbed run's validation cost parts from an undisturbed one's."""


def _number(cell: str) -> float | None:
    """A metrics.csv cell as a float (None for an empty or non-finite one: the report is JSON)."""
    try:
        x = float(cell)
    except ValueError:
        return None
    return x if math.isfinite(x) else None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=3.0)
    ap.add_argument("--every", type=float, default=30.0, help="seconds between faults")
    ap.add_argument("--seed", type=int, default=0, help="the faults' draw")
    ap.add_argument("--train-seed", type=int, default=1234, help="the run's seed (train.seed), both runs")
    ap.add_argument("--epochs", type=int, default=8)
    ap.add_argument("--batches", type=int, default=40)
    ap.add_argument("--no-baseline", action="store_true", help="skip the undisturbed run")
    ap.add_argument("--undisturbed-only", action="store_true",
                    help="only the undisturbed run (at most --tail-minutes): one seed of a soak's spread")
    ap.add_argument("--tail-minutes", type=float, default=15.0,
                    help="how long the run may go on undisturbed after the faults end before it is stopped")
    ap.add_argument("--out", default="", help="also write the report (both runs) to this JSON file")
    ap.add_argument("--script", default="", metavar="KIND:ROLE,...",
                    help="faults to apply first, in order (e.g. kill:learner,partition:a0,stop:gateway)")
    args = ap.parse_args(argv)
    bad_script = [f for f in args.script.split(",") if f and f.partition(":")[0] not in FAULTS]
    if not (args.minutes > 0 and args.every > 0 and args.epochs >= 1 and args.batches >= 1) or bad_script \
            or (args.undisturbed_only and args.no_baseline):
        print(f"chaos.py: --minutes and --every must be > 0, --epochs and --batches >= 1, --script faults one of "
              f"{', '.join(FAULTS)}{f' (got {bad_script[0]!r})' if bad_script else ''}"
              "; not both --undisturbed-only and --no-baseline",
              file=sys.stderr)
        return 2
    print(describe(), flush=True)
    for sig in (signal.SIGINT, signal.SIGTERM):  # a stop request ends the run cleanly, then reports
        signal.signal(sig, on_stop_signal)
    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as d:
        runs = [("chaos", True)] if not args.undisturbed_only else []
        runs += [] if args.no_baseline else [("undisturbed", False)]
        for name, faults in runs:
            if INTERRUPTED:
                break
            print(f"== {name}", flush=True)
            c = Chaos(Path(d), name, args.epochs, args.batches, args.train_seed)
            c.script = [f for f in args.script.split(",") if f] if faults else []
            cap = args.tail_minutes if args.undisturbed_only else args.minutes + args.tail_minutes
            c.run(args.minutes, args.every, args.seed, faults, cap_minutes=cap)
            out[name] = c.report()
            print(json.dumps(out[name], indent=1), flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps({"machine": describe(), "args": vars(args), **out}, indent=1))
    ch = out.get("chaos")
    if ch is not None:
        print(f"chaos: {ch['epochs']} epochs, version {ch['version']}, {ch['lives']} learner lives ({ch['resumes']} "
              f"resumed from a checkpoint), {len(ch['disk_full_writes'])} writes on a full disk; batches in the "
              f"metrics rows {ch['accepted_in_rows']} (one per update: the version); replays refused as duplicates "
              f"in the last life {ch['last_life']['duplicates']}; processes left {len(ch['processes_left'])}, temp "
              f"files left {len(ch['temp_files_left'])}")
    if "undisturbed" in out:
        print(f"final validation cost: chaos {ch['val_cost'] if ch else '-'}, undisturbed "
              f"{out['undisturbed']['val_cost']} ({out['undisturbed']['epochs']} epochs)")
    broken = [what for what, bad in (("the run did not finish", not all(r["finished"] for r in out.values())),
                                     ("processes left behind", any(r["processes_left"] for r in out.values())),
                                     ("temp files left behind", any(r["temp_files_left"] for r in out.values())),
                                     ("an update without its batch in the rows",
                                      # (a run stopped inside an epoch has updates its rows do not have yet)
                                      any(r["finished"] and r["accepted_in_rows"] != r["version"]
                                          for r in out.values())))
              if bad]
    if broken:
        print(f"chaos.py: {'; '.join(broken)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
