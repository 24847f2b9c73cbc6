"""Reliability figures: real runs (launch.local, Zenoh on 127.0.0.1) under repeated faults.

    python -m experiments.reliability [--kills 6] [--out runs/reliability]

1. actor kill -9, repeatedly: 2 actors, one of them SIGKILLed every few seconds; afterwards every
   actor incarnation's sequence numbers must have arrived without a gap (nothing lost in transit)
   and each once (nothing double-counted), and the learner must reach its last version;
2. learner kill -9: the launcher reports it (rc 2, naming the checkpoint); --resume continues
   from the checkpoint's version to the end;
3. gateway kill -9: the launcher restarts it; the actor's jobs are retried; the run ends rc 0;
4. a full disk: a serial run resumed with every file limited to 200 bytes (RLIMIT_FSIZE):
   every write fails, the run trains to its end, tries its last writes once more and then fails
   with one line saying what was not saved (a CheckpointError, never a traceback), and every
   earlier checkpoint is byte for byte intact.

Prints the machine, one line per scenario, and a final RESULT JSON line. A small model (d_h 32,
2 layers, batch 64) keeps it to a few minutes on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

from common.machine import describe
from learner.checkpoint import checkpoint_files, load_checkpoint
from supervision.children import pids_matching as pids

SMALL = ["--preset", "kool-cvrp20", "--batch-size", "64", "--set", "model.embed_dim=32", "--set", "model.ff_hidden=64",
         "--set", "model.encoder_layers=2", "--set", "model.classical_heads=4", "--set", "model.decoder_heads=4",
         "--set", "train.val_size=256", "--set", "train.ttest_size=256", "--set", "train.lr=3e-4"]
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}
ROOT = Path(__file__).resolve().parent.parent


def launch(out: Path, run: str, *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "launch.local", "--runs-dir", str(out), "--run-id", run, *args],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=ENV, cwd=ROOT)


def wait(pred, timeout: float) -> None:
    end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > end:
            raise SystemExit("a scenario did not reach its condition in time")
        time.sleep(0.2)


def actor_kills(out: Path, kills: int) -> dict:
    run = "kills"
    p = launch(out, run, "--actors", "2", "--epochs", "6", "--batches", "40", "--max-restarts", str(kills + 2), *SMALL)
    rng = random.Random(0)
    done = 0
    wait(lambda: (out / run / "metrics.csv").exists() or p.poll() is not None, 300)
    while done < kills and p.poll() is None:
        time.sleep(rng.uniform(2.0, 4.0))
        victim = pids("-m actors", f"--run-id {run}", f"--actor-id a{done % 2}")
        if victim:
            os.kill(victim[0], signal.SIGKILL)
            done += 1
    text, _ = p.communicate(timeout=900)
    stats = json.loads((out / run / "learner_stats.json").read_text())
    seen = stats["seen"]
    gaps = sum(max(s) + 1 - len(set(s)) for s in seen.values() if s)
    double = sum(len(s) - len(set(s)) for s in seen.values()) + stats["duplicates"]
    return {"rc": p.returncode, "kills": done, "incarnations": len(seen), "accepted": stats["accepted"],
            "version": stats["version"], "target": 240, "lost_in_transit": gaps, "double_counted": double,
            "restarts": text.count("restarting it")}


def learner_kill(out: Path) -> dict:
    run = "lkill"
    p = launch(out, run, "--actors", "1", "--epochs", "3", "--batches", "20", "--learner-arg=--checkpoint-every",
               "--learner-arg=5", *SMALL)
    ck = out / run / "checkpoints"

    def checkpointed() -> bool:
        files = checkpoint_files(ck)
        return bool(files) and int(files[-1].stem.split("_")[1]) >= 12
    wait(checkpointed, 300)
    os.kill(pids("-m learner", f"--run-id {run}")[0], signal.SIGKILL)
    text, _ = p.communicate(timeout=120)
    saved = load_checkpoint(out / run)["version"]
    p2 = launch(out, "ignored", "--actors", "1", "--resume", str(out / run))
    text2, _ = p2.communicate(timeout=900)
    log = (out / run / "logs" / "learner.log").read_text().split("resumed")[-1].splitlines()[0]
    final = load_checkpoint(out / run)["version"]
    return {"rc_kill": p.returncode, "reported": "the learner died" in text and f"--resume {run}" in text,
            "checkpoint_version": saved, "resumed_at": int(log.split("version ")[1].split()[0]),
            "rc_resume": p2.returncode, "final_version": final, "target": 60}


def gateway_kill(out: Path) -> dict:
    run = "gkill"
    quantum = ["--preset", "paper", "--batch-size", "16", "--set", "model.embed_dim=16", "--set",
               "model.ff_hidden=32", "--set", "model.encoder_layers=1", "--set", "model.classical_heads=0", "--set",
               "model.quantum_heads=2", "--set", "model.decoder_heads=2", "--set", "train.val_size=64", "--set",
               "train.ttest_size=64"]
    p = launch(out, run, "--actors", "1", "--gateway", "--gateway-arg=--backend=exact", "--epochs", "3",
               "--batches", "12", *quantum)
    log = out / run / "logs" / "learner.log"
    wait(lambda: log.exists() and "epoch 0:" in log.read_text(), 300)
    os.kill(pids("-m qpu_gateway", f"--run-id {run}")[0], signal.SIGKILL)
    text, _ = p.communicate(timeout=900)
    stats = json.loads((out / run / "learner_stats.json").read_text())
    return {"rc": p.returncode, "gateway_restarted": "gateway exited while the learner runs: restarting it" in text,
            "accepted": stats["accepted"], "target": 36}


def disk_full(out: Path) -> dict:
    run = out / "full"
    code = f"""
        import sys
        from learner.trainer import Trainer
        from common.config import load_config
        over = ["model.embed_dim=32", "model.ff_hidden=64", "model.encoder_layers=2", "train.batches_per_epoch=2",
                "train.batch_size=16", "train.val_size=32", "train.ttest_size=64"]
        if sys.argv[1] == "first":
            Trainer(load_config("kool-cvrp20", overrides=over + ["train.epochs=1"]), {str(run)!r}, False).run()
        else:
            import resource
            from common.process import survive_full_disk
            resource.setrlimit(resource.RLIMIT_FSIZE, (200, 200))
            survive_full_disk()
            from common.errors import CheckpointError
            t = Trainer.resume({str(run)!r}, False, {{"epochs": 4}})
            try:
                t.run()
            except CheckpointError as exc:
                print("refused", exc)
            print("write_failures", t.log.write_failures)
    """
    first = subprocess.run([sys.executable, "-c", textwrap.dedent(code), "first"], cwd=ROOT, env=ENV,
                           capture_output=True, text=True, timeout=600)
    before = {f.name: f.read_bytes() for f in checkpoint_files(run / "checkpoints")}
    full = subprocess.run([sys.executable, "-c", textwrap.dedent(code), "full"], cwd=ROOT, env=ENV,
                          capture_output=True, text=True, timeout=600)
    after = {f.name: f.read_bytes() for f in checkpoint_files(run / "checkpoints")}
    failures = int(full.stdout.split("write_failures")[1]) if "write_failures" in full.stdout else -1
    return {"rc_first": first.returncode, "rc_full": full.returncode, "failed_writes_survived": failures,
            "end_refused_in_one_line": "refused" in full.stdout and "could not be written" in full.stdout,
            "earlier_checkpoints_intact": before == after and bool(before)}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--kills", type=int, default=6)
    ap.add_argument("--out", default="runs/reliability")
    args = ap.parse_args(argv)
    out = Path(args.out).resolve()
    if out.exists() and any(out.iterdir()):
        raise SystemExit(f"{out} is not empty: pass another --out")
    out.mkdir(parents=True, exist_ok=True)
    print(describe())
    res = {}
    for name, f in (("actor_kills", lambda: actor_kills(out, args.kills)), ("learner_kill", lambda: learner_kill(out)),
                    ("gateway_kill", lambda: gateway_kill(out)), ("disk_full", lambda: disk_full(out))):
        t0 = time.perf_counter()
        res[name] = f()
        print(f"{name}: {json.dumps(res[name])} ({time.perf_counter() - t0:.0f} s)", flush=True)
    print("RESULT " + json.dumps(res))


if __name__ == "__main__":
    main()
