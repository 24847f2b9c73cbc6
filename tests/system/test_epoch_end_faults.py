"""A kill -9 at every write of an epoch end, with a real learner process: nothing that finished is
lost, and the resumed run ends where a run without the kill ends.

The second epoch's end of a small serial run writes, in order: the new checkpoint's digest and
data (version 6), metrics.csv, the epoch end's second save of version 6 (both digests, the data,
the digest alone). `tests/faults/sitecustomize.py` makes the learner kill itself halfway through
one of those writes (a temp file half written); `--resume` must then land on the newest version
whose save finished (6 once its first data write is done, else 3; the run complete once the
second's data write is done), every checkpoint on disk must pass its digest, and the finished
run's metrics must equal those of the same run never killed. A kill at each deletion of the
rotation (a four-epoch run, whose last epoch end rotates the oldest checkpoint out) likewise.

A full disk at each of the same six writes (two per run, at the two epoch ends, three runs): the
learner says so in one line, goes on to the run's end (where a failed last write is tried once
more), every checkpoint on disk passes its digest, the newest is the finished version 6, and the
metrics equal those of the run never hit. When the disk is still full at that retry, the run ends
with one line and exit 2, and `--resume` finishes it to the same metrics.
"""

from __future__ import annotations

import csv
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from learner.checkpoint import checkpoint_files, load_checkpoint, verify, version_of
from tests.helpers import ENV, ROOT

ARGS = ["--serial", "--epochs", "2", "--batches", "3", "--preset", "kool-cvrp20", "--batch-size", "32",
        "--set", "model.embed_dim=16", "--set", "model.ff_hidden=32", "--set", "model.encoder_layers=1",
        "--set", "train.val_size=64", "--set", "train.ttest_size=64", "--no-rerun", "--no-progress"]
EPOCH_END = ["ckpt_000000006.pt.sha256#1", "ckpt_000000006.pt#1", "metrics.csv#2", "ckpt_000000006.pt.sha256#2",
             "ckpt_000000006.pt#2", "ckpt_000000006.pt.sha256#3"]


def _launch(runs: Path, *args: str, kill_at: str | None = None, log: Path | None = None,
            full_at: tuple[str, ...] = (), kill_at_unlink: str | None = None) -> subprocess.CompletedProcess[str]:
    env = dict(ENV)
    if kill_at is not None or full_at or kill_at_unlink is not None:
        env.update({"PYTHONPATH": str(ROOT / "tests" / "faults"), "QROUTE_WRITE_LOG": str(log)})
    if kill_at is not None:
        env["QROUTE_KILL_AT_WRITE"] = kill_at
    if kill_at_unlink is not None:
        env["QROUTE_KILL_AT_UNLINK"] = kill_at_unlink
    if full_at:
        env["QROUTE_FULL_AT_WRITE"] = ",".join(full_at)
    return subprocess.run([sys.executable, "-m", "launch.local", "--runs-dir", str(runs), *args], capture_output=True,
                          text=True, env=env, cwd=ROOT, timeout=600)


def _rows(run_dir: Path) -> list[tuple[str, ...]]:
    with (run_dir / "metrics.csv").open(newline="") as f:
        return [(r["epoch"], r["version"], r["cost"], r["baseline_cost"], r["val_cost"]) for r in csv.DictReader(f)]


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> tuple[list[tuple[str, ...]], list[str]]:
    """The run never killed: its metrics rows, and the writes it made (the epoch end's among them)."""
    runs = tmp_path_factory.mktemp("reference")
    log = runs / "writes.txt"
    r = _launch(runs, "--run-id", "r", *ARGS, kill_at="", log=log)
    assert r.returncode == 0, r.stderr
    writes = log.read_text().split()
    at = writes.index(EPOCH_END[0])
    assert writes[at:at + len(EPOCH_END)] == EPOCH_END, writes  # the epoch end writes what this test kills
    return _rows(runs / "r"), writes


@pytest.mark.parametrize("at", EPOCH_END)
def test_a_kill_at_any_write_of_an_epoch_end_loses_nothing_that_finished(
        tmp_path: Path, at: str, reference: tuple[list[tuple[str, ...]], list[str]]) -> None:
    rows, _ = reference
    log = tmp_path / "writes.txt"
    killed = _launch(tmp_path, "--run-id", "r", *ARGS, kill_at=at, log=log)
    assert killed.returncode == -9, killed.stderr  # it died at that write
    finished = log.read_text().split()
    assert at not in finished and all(w in finished for w in EPOCH_END[:EPOCH_END.index(at)])
    run_dir = tmp_path / "r"
    newest = 6 if "ckpt_000000006.pt#1" in finished else 3
    files = checkpoint_files(run_dir / "checkpoints")
    assert all(verify(f) is None for f in files)  # whatever the kill interrupted, every checkpoint is whole
    assert max(version_of(f) for f in files) == newest  # nothing that finished was lost
    resumed = _launch(tmp_path, "--resume", str(run_dir), "--no-rerun", "--no-progress")
    assert resumed.returncode == 0, resumed.stderr
    out = resumed.stderr + resumed.stdout
    started = re.search(r"resuming \S+ at epoch \d+, version (\d+)", out)
    if started is None:  # the second save of version 6 (the epoch done) had landed: nothing left to train
        assert "is complete: 2 of 2 epochs done" in out and "ckpt_000000006.pt#2" in finished, out
    else:
        assert int(started.group(1)) == newest  # from the newest save that finished
    assert _rows(run_dir) == rows  # and ends as the run that was never killed
    final = load_checkpoint(run_dir)
    assert final["version"] == 6 and final["epoch"] == 2
    if started is not None:  # a learner that starts (holding the run's lock) removes what a killed write left
        assert not list(run_dir.rglob(".*.tmp"))
    assert os.path.exists(run_dir / "checkpoints" / "ckpt_000000006.pt.sha256")


# each run: one write of the first epoch end (version 3) and a different one of the second (version
# 6); the three runs refuse each of the six writes once
FULL = [("ckpt_000000003.pt.sha256#1", "ckpt_000000006.pt#1"), ("metrics.csv#1", "ckpt_000000006.pt.sha256#2"),
        ("ckpt_000000003.pt#2", "ckpt_000000006.pt.sha256#3")]
# the epoch end's second save, or its metrics, refused again when the run's end tries once more
STAYS_FULL = [("ckpt_000000006.pt.sha256#2", "ckpt_000000006.pt.sha256#3"), ("metrics.csv#2", "metrics.csv#3")]


@pytest.mark.parametrize("full", FULL + STAYS_FULL, ids=lambda f: "+".join(f))
def test_a_full_disk_at_writes_of_an_epoch_end_loses_nothing(
        tmp_path: Path, full: tuple[str, ...], reference: tuple[list[tuple[str, ...]], list[str]]) -> None:
    rows, writes = reference
    assert full in STAYS_FULL or all(w in writes for w in full)  # writes the run makes
    log = tmp_path / "writes.txt"
    hit = _launch(tmp_path, "--run-id", "r", *ARGS, log=log, full_at=full)
    done = log.read_text().split()
    assert [w for w in done if w.startswith("full:")] == [f"full:{w}" for w in full]
    out = hit.stderr + hit.stdout
    checkpoints = sum(1 for w in full if w.startswith("ckpt_"))  # one line each, naming what was not saved
    assert out.count("not written (No space left on device)") == checkpoints, out
    assert out.count("No space left on device") == len(full), out
    assert out.count("metrics.csv not updated") == len(full) - checkpoints, out
    run_dir = tmp_path / "r"
    files = checkpoint_files(run_dir / "checkpoints")
    assert all(verify(f) is None for f in files)  # whatever failed, every checkpoint is whole
    assert max(version_of(f) for f in files) == 6  # and version 6's save (one of the two) finished
    assert not list(run_dir.rglob(".*.tmp"))
    final = load_checkpoint(run_dir)
    if full not in STAYS_FULL:  # one write refused: survived, the run's end saved, the metrics complete
        assert hit.returncode == 0, hit.stderr
        assert (final["version"], final["epoch"]) == (6, 2)
        assert _rows(run_dir) == rows
        return
    # the disk still full at the end's retry: the run says so and fails; --resume finishes it
    assert hit.returncode == 2 and "could not be written at the run's end" in hit.stderr, hit.stderr
    resumed = _launch(tmp_path, "--resume", str(run_dir), "--no-rerun", "--no-progress")
    assert resumed.returncode == 0, resumed.stderr
    assert _rows(run_dir) == rows
    final = load_checkpoint(run_dir)
    assert (final["version"], final["epoch"]) == (6, 2)


# four epochs: the fourth epoch end's first save (version 12) rotates version 3 out (three kept)
ROTATION = ["ckpt_000000003.pt#1", "ckpt_000000003.pt.sha256#1"]


@pytest.fixture(scope="module")
def reference4(tmp_path_factory: pytest.TempPathFactory) -> list[tuple[str, ...]]:
    runs = tmp_path_factory.mktemp("reference4")
    log = runs / "writes.txt"
    r = _launch(runs, "--run-id", "r", *ARGS, "--epochs", "4", kill_at="", log=log)
    assert r.returncode == 0, r.stderr
    done = log.read_text().split()
    assert [w for w in done if w.startswith("unlink:")] == [f"unlink:{w}" for w in ROTATION], done
    return _rows(runs / "r")


@pytest.mark.parametrize("at", ROTATION)
def test_a_kill_in_the_rotation_loses_nothing(tmp_path: Path, at: str, reference4: list[tuple[str, ...]]) -> None:
    """kill -9 at each deletion of the rotation (the old checkpoint, then its digest): the files
    left pass their digests, version 12 is there, and the resumed run ends as the one never killed."""
    log = tmp_path / "writes.txt"
    killed = _launch(tmp_path, "--run-id", "r", *ARGS, "--epochs", "4", kill_at_unlink=at, log=log)
    assert killed.returncode == -9, killed.stderr
    run_dir = tmp_path / "r"
    files = checkpoint_files(run_dir / "checkpoints")
    assert all(verify(f) is None for f in files) and max(version_of(f) for f in files) == 12
    resumed = _launch(tmp_path, "--resume", str(run_dir), "--no-rerun", "--no-progress")
    assert resumed.returncode == 0, resumed.stderr
    assert _rows(run_dir) == reference4
    final = load_checkpoint(run_dir)
    assert (final["version"], final["epoch"]) == (12, 4)
    left = sorted(p.name for p in (run_dir / "checkpoints").iterdir())
    assert "ckpt_000000003.pt" not in left and "ckpt_000000003.pt.sha256" not in left  # the rotation finished
