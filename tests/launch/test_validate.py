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


def test_set_of_judges_checkpoints_of_other_sizes_on_one_runs_set(tmp_path: Path) -> None:
    """`--set-of B`: A's and B's checkpoints (sizes 8..10 and 12..14) on B's validation set; B's
    figure is B's own val_cost, and without it the size mismatch is refused in one line."""
    runs = {}
    for name, lo, hi in (("a", 8, 10), ("b", 12, 14)):
        cfg = small_config("general-cvrp", epochs=1)
        cfg.problem.num_customers, cfg.problem.num_customers_max = lo, hi
        runs[name] = Trainer(cfg, tmp_path / name, progress=False).run()[-1]
    a, b = (checkpoint_files(tmp_path / n / "checkpoints")[-1] for n in "ab")
    r = call_module("launch.validate", str(a), str(b), "--threads", "1")
    assert r.returncode == 2 and r.stderr.startswith(f"error: {b}: another problem than {a}'s")
    assert len(r.stderr.strip().splitlines()) == 1
    out = tmp_path / "cross.csv"
    r = call_module("launch.validate", str(a), str(b), "--set-of", str(tmp_path / "b"), "--csv", str(out),
                    "--threads", "1")
    assert r.returncode == 0, r.stderr
    assert "n = 12, 13, 14" in r.stdout
    table = {Path(t["checkpoint"]).parent.parent.name: float(t["mean"]) for t in csv.DictReader(out.open())}
    assert table["b"] == pytest.approx(runs["b"]["val_cost"], rel=1e-5)
    assert table["a"] != pytest.approx(runs["a"]["val_cost"], rel=1e-3)  # another set: larger instances
    sd = small_config("kool-sdvrp20", epochs=1)
    Trainer(sd, tmp_path / "sd", progress=False).run()
    r = call_module("launch.validate", str(checkpoint_files(tmp_path / "sd" / "checkpoints")[-1]),
                    "--set-of", str(b), "--threads", "1")
    assert r.returncode == 2 and "a sdvrp model" in r.stderr and len(r.stderr.strip().splitlines()) == 1
