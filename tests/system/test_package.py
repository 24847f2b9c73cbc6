"""The package is self-contained: a non-editable install of the built wheel, used from another
folder, trains `japan-proxy` and runs the CVRPLIB suite from the data it ships.

The wheel is built once and installed with `--no-deps --target` into a temporary folder that
comes first on PYTHONPATH (the dependencies are this environment's; the repository itself is not
on the path: the test checks that every module and data file is read from the install)."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers import ROOT


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, str]]:
    tmp = tmp_path_factory.mktemp("wheel")
    pip = [sys.executable, "-m", "pip", "-q"]
    subprocess.run([*pip, "wheel", "--no-deps", "--no-build-isolation", "-w", str(tmp / "dist"), str(ROOT)],
                   check=True, capture_output=True, timeout=600)
    wheel = next((tmp / "dist").glob("qroute-*.whl"))
    subprocess.run([*pip, "install", "--no-deps", "--target", str(tmp / "site"), str(wheel)], check=True,
                   capture_output=True, timeout=600)
    env = {**os.environ, "PYTHONPATH": str(tmp / "site"), "PYTHONUNBUFFERED": "1"}
    return tmp, env


def _run(args: list[str], cwd: Path, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=600)


def test_the_installed_wheel_trains_japan_proxy_and_runs_a_suite_from_another_folder(installed) -> None:
    tmp, env = installed
    elsewhere = tmp / "elsewhere"
    elsewhere.mkdir()
    where = _run(["-c", "import common, launch.eval; from common import data_path; "
                        "print(common.__file__); print(launch.eval.DATA)"], elsewhere, env)
    assert where.returncode == 0, where.stderr
    assert all(line.startswith(str(tmp / "site")) for line in where.stdout.split())  # not the repository
    train = _run(["-m", "launch.local", "--actors", "0", "--preset", "japan-proxy", "--epochs", "1", "--batches", "2",
                  "--batch-size", "8", "--run-id", "jp", "--no-progress", "--no-rerun", "--set", "model.embed_dim=16",
                  "--set", "model.ff_hidden=32", "--set", "model.encoder_layers=1", "--set", "train.val_size=16",
                  "--set", "train.ttest_size=32"], elsewhere, env)
    assert train.returncode == 0, train.stdout + train.stderr
    assert "km" in train.stdout  # the proxy's costs, read from the shipped data set
    with (elsewhere / "runs" / "jp" / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 1 and float(rows[0]["val_cost_km"]) > 0
    ev = _run(["-m", "launch.eval", "--checkpoint", "runs/jp", "--suite", "cvrplib", "--limit", "1", "--out", "ev"],
              elsewhere, env)
    assert ev.returncode == 0, ev.stdout + ev.stderr
    for name in ("A", "B", "E", "P", "X", "XML100"):  # one instance of every set, with its reference
        with (elsewhere / "ev" / name / "summary.csv").open() as f:
            (row,) = list(csv.DictReader(f))
        assert (elsewhere / "ev" / name / f"{row['instance']}.sol").is_file()
        assert float(row["cost"]) > 0 and float(row["reference"]) > 0
