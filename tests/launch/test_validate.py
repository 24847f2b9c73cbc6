"""launch.validate: checkpoints judged on their run's validation set, as the learner judged them."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from learner.checkpoint import checkpoint_files
from learner.trainer import Trainer
from tests.helpers import call_module, small_config


def test_validate_recomputes_each_epochs_val_cost_of_a_run_across_sizes(tmp_path: Path) -> None:
    cfg = small_config("general-cvrp", epochs=2)
    cfg.problem.num_customers, cfg.problem.num_customers_max = 8, 12
    rows = Trainer(cfg, tmp_path / "run", progress=False).run()
    files = checkpoint_files(tmp_path / "run" / "checkpoints")
    assert [int(f.stem.split("_")[1]) for f in files] == [r["version"] for r in rows]
    for extra in ([], ["--recalibrate"]):  # an epoch end's checkpoint: its norms are the calibration set's
        out = tmp_path / f"v{len(extra)}.csv"
        r = call_module("launch.validate", str(tmp_path / "run"), "--csv", str(out), "--threads", "1", *extra)
        assert r.returncode == 0, r.stderr
        assert "n = 8, 9, 10, 11, 12" in r.stdout
        table = list(csv.DictReader(out.open()))
        assert [int(t["version"]) for t in table] == [row["version"] for row in rows]
        for t, row in zip(table, rows):
            assert float(t["mean"]) == pytest.approx(row["val_cost"], rel=1e-5)
            per_size = [float(t[f"n{n}"]) for n in range(8, 13)]  # 32 instances: 7, 7, 6, 6, 6 per size
            assert float(t["mean"]) == pytest.approx(sum(c * m for c, m in zip([7, 7, 6, 6, 6], per_size)) / 32,
                                                     rel=1e-5)
        best = min(table, key=lambda t: float(t["mean"]))
        assert f"lowest mean: {best['checkpoint']}" in r.stdout


def test_validate_says_what_is_wrong_in_one_line(tmp_path: Path, checkpoint: Path) -> None:
    r = call_module("launch.validate", str(tmp_path / "nothing"))
    assert r.returncode == 2 and r.stderr.strip() == f"error: {tmp_path / 'nothing'}: no such checkpoint or run"
    r = call_module("launch.validate", str(checkpoint), "--num", "0")
    assert r.returncode == 2 and r.stderr.strip() == "error: --num must be >= 1"
