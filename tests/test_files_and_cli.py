"""VRPLIB files, .sol output, evaluation CLI and bad-input handling (one line, exit 2)."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import vrplib

from common.errors import InstanceError
from common.vrp.files import read_instance, read_solution, write_solution
from common.vrp.validate import routes_to_actions
from learner.trainer import Trainer
from tests.helpers import small_config

ROOT = Path(__file__).parent.parent


def test_reference_solution_recosts_to_stated_value(data_dir: Path) -> None:
    fi = read_instance(data_dir / "A-n32-k5.vrp")
    assert fi.num_customers == 31 and fi.capacity == 100 and not fi.split and fi.round_distances
    routes, stated = read_solution(data_dir / "A-n32-k5.sol")
    assert fi.cost(routes_to_actions(routes)) == stated == 784
    sd = read_instance(data_dir / "SD1.vrp")
    assert sd.split and sd.demand.sum() == 600
    inst = sd.to_instances()
    assert float(inst.locs.min()) == 0.0 and float(inst.locs.max()) == 1.0


def test_sol_round_trip(tmp_path: Path, data_dir: Path) -> None:
    fi = read_instance(data_dir / "P-n16-k8.vrp")
    routes, stated = read_solution(data_dir / "P-n16-k8.sol")
    actions = routes_to_actions(routes)
    path = write_solution(tmp_path / "x.sol", actions, fi.cost(actions))
    again = vrplib.read_solution(path)
    assert again["routes"] == routes and again["cost"] == fi.cost(actions)


BAD = {
    "missing_depot": ("NAME : x\nTYPE : CVRP\nDIMENSION : 3\nEDGE_WEIGHT_TYPE : EUC_2D\nCAPACITY : 10\n"
                      "NODE_COORD_SECTION\n1 0 0\n2 1 1\n3 2 2\nDEMAND_SECTION\n1 0\n2 3\n3 4\nEOF\n", "DEPOT"),
    "negative": ("NAME : x\nTYPE : CVRP\nDIMENSION : 3\nEDGE_WEIGHT_TYPE : EUC_2D\nCAPACITY : 10\n"
                 "NODE_COORD_SECTION\n1 0 0\n2 1 1\n3 2 2\nDEMAND_SECTION\n1 0\n2 -3\n3 4\n"
                 "DEPOT_SECTION\n1\n-1\nEOF\n", "negative"),
    "nan": ("NAME : x\nTYPE : CVRP\nDIMENSION : 3\nEDGE_WEIGHT_TYPE : EUC_2D\nCAPACITY : 10\n"
            "NODE_COORD_SECTION\n1 0 0\n2 1 1\n3 2 2\nDEMAND_SECTION\n1 0\n2 nan\n3 4\n"
            "DEPOT_SECTION\n1\n-1\nEOF\n", "NaN"),
    "over_capacity": ("NAME : x\nTYPE : CVRP\nDIMENSION : 3\nEDGE_WEIGHT_TYPE : EUC_2D\nCAPACITY : 10\n"
                      "NODE_COORD_SECTION\n1 0 0\n2 1 1\n3 2 2\nDEMAND_SECTION\n1 0\n2 30\n3 4\n"
                      "DEPOT_SECTION\n1\n-1\nEOF\n", "exceeds capacity"),
    "dimension": ("NAME : x\nTYPE : CVRP\nDIMENSION : 4\nEDGE_WEIGHT_TYPE : EUC_2D\nCAPACITY : 10\n"
                  "NODE_COORD_SECTION\n1 0 0\n2 1 1\n3 2 2\nDEMAND_SECTION\n1 0\n2 3\n3 4\n"
                  "DEPOT_SECTION\n1\n-1\nEOF\n", "DIMENSION"),
    "garbage": ("\x00\x01 this is not vrplib at all {{{\n", "missing|cannot parse"),
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_malformed_instances_raise_clear_errors(tmp_path: Path, name: str) -> None:
    text, needle = BAD[name]
    path = tmp_path / f"{name}.vrp"
    path.write_text(text)
    with pytest.raises(InstanceError, match=needle):
        read_instance(path)


def run(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], cwd=cwd, capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run_dir = tmp_path_factory.mktemp("run") / "r"
    Trainer(small_config("kool-cvrp20", epochs=1), run_dir, progress=False).run()
    return run_dir


def test_eval_writes_valid_sol_files(tmp_path: Path, checkpoint: Path, data_dir: Path) -> None:
    inst_dir = tmp_path / "inst"
    inst_dir.mkdir()
    for f in ("A-n32-k5.vrp", "A-n32-k5.sol", "SD1.vrp", "P-n16-k8.vrp"):
        (inst_dir / f).write_bytes((data_dir / f).read_bytes())
    out = tmp_path / "out"
    r = run("-m", "launch.eval", "--checkpoint", str(checkpoint), "--instances", str(inst_dir),
            "--decode", "sample:4", "--out", str(out), "--reference", "pyvrp", "--pyvrp-time", "0.2")
    assert r.returncode == 0, r.stderr
    rows = (out / "summary.csv").read_text().splitlines()[1:]
    assert len(rows) == 3
    for row in rows:
        name, n, cost, ref, src, gap, _ = row.split(",")
        fi = read_instance(inst_dir / f"{name}.vrp")
        routes, stated = read_solution(out / f"{name}.sol")
        recost = fi.cost(routes_to_actions(routes))  # the validator: raises if infeasible
        assert recost == pytest.approx(float(cost)) == pytest.approx(stated)
        assert float(ref) <= float(cost) + 1e-6  # PyVRP beats an untrained policy
        assert "pyvrp" in src and (("upper bound" in src) == fi.split)
        assert float(gap) == pytest.approx(100 * (float(cost) - float(ref)) / float(ref), rel=1e-3)
    r = run("-m", "launch.eval", "--checkpoint", str(checkpoint), "--instances", str(data_dir / "A-n32-k5.vrp"),
            "--out", str(tmp_path / "o2"))
    assert r.returncode == 0 and "A-n32-k5.sol (re-costed)" in (tmp_path / "o2" / "summary.csv").read_text()


@pytest.mark.parametrize(
    "args, needle",
    [
        (["-m", "launch.local", "--preset", "nope"], "unknown preset"),
        (["-m", "launch.local", "--set", "train.lr=-1"], "train.lr must be positive"),
        (["-m", "launch.local", "--set", "train.batch_size=abc"], "bad value for train.batch_size"),
        (["-m", "launch.local", "--set", "model.nonsense=1"], "unknown config field model.nonsense"),
        (["-m", "launch.eval", "--checkpoint", "/nonexistent.pt", "--instances", "kool-cvrp20", "--out", "x"],
         "checkpoint not found"),
        (["-m", "launch.eval", "--checkpoint", "CKPT", "--instances", "kool-cvrp20", "--decode", "beam",
          "--out", "x"], "--decode must be"),
        (["-m", "launch.eval", "--checkpoint", "CKPT", "--instances", "BAD", "--out", "x"], "negative demand"),
        (["-m", "launch.local", "--actors", "2", "--set", "train.batch_size=-4"], "train.batch_size"),
        (["-m", "launch.local", "--actors", "2", "--run-id", "a/b"], "run id 'a/b' must be 1-64"),
        (["-m", "actors", "--run-id", "r", "--max-inflight", "0"], "--max-inflight must be > 0"),
        (["-m", "learner", "--run-id", "r", "--publish-every", "0"], "--publish-every must be > 0"),
        (["-m", "qpu_gateway", "--run-id", "r", "--rounds", "0"], "--rounds must be > 0"),
        (["-m", "qpu_gateway", "--run-id", "r", "--chip", "square:0x3"], "a lattice needs rows, cols >= 1"),
        (["-m", "qpu_gateway", "--run-id", "r", "--readout-p01", "0.7"], "noise p01 = 0.7 must be in [0, 0.5)"),
    ],
)
def test_bad_input_one_line_exit_2(tmp_path: Path, checkpoint: Path, args: list[str], needle: str) -> None:
    bad = tmp_path / "bad.vrp"
    bad.write_text(BAD["negative"][0])
    args = [str(checkpoint) if a == "CKPT" else str(bad) if a == "BAD" else a for a in args]
    r = run(*args, "--runs-dir", str(tmp_path)) if "launch.local" in args else run(*args)
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and needle in lines[0], r.stderr
    assert "Traceback" not in r.stderr


def test_corrupt_checkpoint_is_not_overwritten(tmp_path: Path) -> None:
    bad = tmp_path / "ckpt.pt"
    bad.write_bytes(b"\x80garbage")
    r = run("-m", "launch.eval", "--checkpoint", str(bad), "--instances", "kool-cvrp20", "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "cannot read checkpoint" in r.stderr
    assert bad.read_bytes() == b"\x80garbage" and not (tmp_path / "o").exists()


def test_generated_instances_are_seeded() -> None:
    from common.vrp import generate

    cfg = small_config("paper")
    a, b = generate(cfg.problem, 4, 7), generate(cfg.problem, 4, 7)
    assert np.array_equal(a.locs.numpy(), b.locs.numpy())
    d = a.demand[:, 1:]
    assert a.split and d.min() >= 1 and d.max() <= 23 and float(a.capacity[0]) == 10


def test_eval_suite_runner_on_small_sets(tmp_path: Path, data_dir: Path) -> None:
    """Two small instances of each set (a mini copy of the shared layout): every .sol re-reads with
    vrplib and re-costs with the validator, and gaps are measured against the shipped references."""
    import shutil

    import vrplib

    from common.vrp.files import read_instance
    from common.vrp.validate import check_solution, routes_to_actions
    from launch.eval import main as eval_main
    from learner.trainer import Trainer

    root = tmp_path / "instances"
    for kind, name, files in (("CVRP", "A", ["A-n32-k5", "A-n33-k5"]), ("CVRP", "P", ["P-n16-k8", "P-n19-k2"]),
                              ("SDVRP", "SET-1", ["SD1", "SD2"])):
        (root / kind / name).mkdir(parents=True)
        for f in files:
            for ext in (".vrp", ".sol"):
                if (data_dir / f"{f}{ext}").exists():
                    shutil.copy(data_dir / f"{f}{ext}", root / kind / name)
    shutil.copy(data_dir / "bks.csv", root / "SDVRP")
    cfg = small_config("kool-cvrp20")
    t = Trainer(cfg, tmp_path / "run", progress=False)
    t.save()
    out = tmp_path / "eval"
    for suite, sets in (("cvrplib", "A,P"), ("dimacs-sdvrp", "SET-1")):
        assert eval_main(["--checkpoint", str(tmp_path / "run"), "--suite", suite, "--sets", sets, "--limit", "2",
                          "--data-dir", str(root), "--out", str(out)]) == 0
    for name, kind in (("A", "CVRP"), ("P", "CVRP"), ("SET-1", "SDVRP")):
        with (out / name / "summary.csv").open() as f:
            rows = list(csv.DictReader(f))
        assert len(rows) == 2
        for r in rows:
            fi = read_instance(root / kind / name / f"{r['instance']}.vrp")
            sol = vrplib.read_solution(str(out / name / f"{r['instance']}.sol"))
            cost = check_solution(fi.coords, fi.demand, fi.capacity, routes_to_actions(sol["routes"]), fi.split,
                                  fi.round_distances)
            assert abs(cost - float(r["cost"])) < 1e-6 * max(1, cost) + 0.5
            assert r["reference"] and float(r["gap_pct"]) >= 0.0  # never better than the best known
