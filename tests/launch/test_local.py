"""launch.local in serial mode: SIGTERM or Ctrl-C mid-run checkpoints, exits 0, and the resumed run
finishes the same budget with every epoch counted once."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from learner.checkpoint import latest_checkpoint, load_checkpoint
from tests.helpers import ENV, ROOT, SMALL, metrics, wait_for


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_stops_a_serial_run_with_a_checkpoint_and_resume_finishes_it(tmp_path: Path, sig: int) -> None:
    run = tmp_path / "r"
    args = [sys.executable, "-m", "launch.local", "--actors", "0", "--runs-dir", str(tmp_path), "--run-id", "r",
            "--no-progress", "--no-rerun", *SMALL, "--epochs", "2", "--batches", "40"]
    p = subprocess.Popen(args, cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    wait_for(lambda: (run / "metrics.csv").exists(), timeout=600)  # the first epoch is done
    p.send_signal(sig)
    out, _ = p.communicate(timeout=600)
    assert p.returncode == 0, out
    m = re.search(r"stopped at epoch (\d+) \(\+(\d+) steps\), version (\d+); checkpoint written", out)
    assert m, out
    epoch, steps, version = map(int, m.groups())
    ck = load_checkpoint(latest_checkpoint(run / "checkpoints"))
    assert (ck["epoch"], ck["epoch_steps"], ck["version"]) == (epoch, steps, version)
    assert version == 40 * epoch + steps and version >= 40
    r = subprocess.run([sys.executable, "-m", "launch.local", "--resume", str(run), "--no-progress", "--no-rerun"],
                       cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout + r.stderr
    final = load_checkpoint(latest_checkpoint(run / "checkpoints"))
    assert final["version"] == 80 and final["epoch"] == 2
    assert [int(row["epoch"]) for row in metrics(run)] == [0, 1]
