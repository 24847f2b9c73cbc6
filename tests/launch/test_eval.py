"""The evaluation CLI (launch.eval): .sol files re-read and re-costed, references and gaps, suites,
and a corrupt checkpoint left as it was."""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path

import pytest

from common.vrp.files import read_instance, read_solution
from common.vrp.solution import routes_to_actions
from learner.trainer import Trainer
from tests.helpers import call_module, small_config
from tests.helpers import run_module as run


def test_eval_writes_valid_sol_files(tmp_path: Path, checkpoint: Path, data_dir: Path) -> None:
    inst_dir = tmp_path / "inst"
    inst_dir.mkdir()
    for f in ("A-n32-k5.vrp", "A-n32-k5.sol", "SD1.vrp", "P-n16-k8.vrp"):
        (inst_dir / f).write_bytes((data_dir / f).read_bytes())
    out = tmp_path / "out"
    r = call_module("launch.eval", "--checkpoint", str(checkpoint), "--instances", str(inst_dir),
                    "--decode", "sample:4", "--out", str(out), "--reference", "pyvrp", "--pyvrp-time", "0.2")
    assert r.returncode == 0, r.stderr
    rows = (out / "summary.csv").read_text().splitlines()[1:]
    assert len(rows) == 3
    for row in rows:
        name, n, cost, ref, src, gap, _, unmodelled, polished, _, _, used, ref_used, pol_used, fleet = row.split(",")
        assert unmodelled == "" and polished == "" == pol_used  # no --polish
        fi = read_instance(inst_dir / f"{name}.vrp")
        routes, stated = read_solution(out / f"{name}.sol")
        assert int(used) == len(routes) and int(ref_used) >= 1  # PyVRP's reference: its routes counted
        # --fleet file (the default): A-n32-k5 and P-n16-k8 state 5 and 8 trucks, SD1 nothing;
        # PyVRP's reference gets that many vehicles
        assert fleet == {"A-n32-k5": "5", "P-n16-k8": "8", "SD1": ""}[name]
        if fleet:
            assert int(ref_used) <= int(fleet) and f"{fleet} vehicles" in src
        recost = fi.cost(routes_to_actions(routes))  # the validator: raises if infeasible
        assert recost == pytest.approx(float(cost)) == pytest.approx(stated)
        assert float(ref) <= float(cost) + 1e-6  # PyVRP beats an untrained policy
        assert "pyvrp" in src and (("upper bound" in src) == fi.split)
        assert float(gap) == pytest.approx(100 * (float(cost) - float(ref)) / float(ref), rel=1e-3)
    r = call_module("launch.eval", "--checkpoint", str(checkpoint), "--instances", str(data_dir / "A-n32-k5.vrp"),
                    "--out", str(tmp_path / "o2"))
    assert r.returncode == 0 and "A-n32-k5.sol (re-costed)" in (tmp_path / "o2" / "summary.csv").read_text()


def test_polish_is_reported_apart_and_never_worse(tmp_path: Path, checkpoint: Path, data_dir: Path) -> None:
    """--polish pyvrp:S: NAME.sol keeps the policy's routes, NAME.polished.sol the better of those
    and PyVRP's search from them; both re-read by vrplib, re-costed, and named in the file."""
    inst_dir = tmp_path / "inst"
    inst_dir.mkdir()
    for f in ("A-n32-k5.vrp", "A-n32-k5.sol", "SD1.vrp"):
        (inst_dir / f).write_bytes((data_dir / f).read_bytes())
    out = tmp_path / "out"
    r = call_module("launch.eval", "--checkpoint", str(checkpoint), "--instances", str(inst_dir), "--out", str(out),
                    "--polish", "pyvrp:0.2")
    assert r.returncode == 0, r.stderr
    with (out / "summary.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2
    for row in rows:
        fi = read_instance(inst_dir / f"{row['instance']}.vrp")
        own, _ = read_solution(out / f"{row['instance']}.sol")
        pol, stated = read_solution(out / f"{row['instance']}.polished.sol")
        assert fi.cost(routes_to_actions(own)) == pytest.approx(float(row["cost"]))
        assert fi.cost(routes_to_actions(pol)) == pytest.approx(float(row["polished_cost"])) == pytest.approx(stated)
        assert int(row["routes"]) == len(own) and int(row["polished_routes"]) == len(pol)
        # never worse, unless the policy's routes break the file's fleet and the polish's keep it
        beyond = bool(row["fleet"]) and len(own) > int(row["fleet"])
        assert float(row["polished_cost"]) <= float(row["cost"]) or (beyond and len(pol) <= int(row["fleet"]))
        assert float(row["polish_s"]) > 0
        if row["reference"]:
            ref = float(row["reference"])
            assert float(row["polished_gap_pct"]) == pytest.approx(100 * (float(row["polished_cost"]) - ref) / ref,
                                                                   rel=1e-3)
        assert "Source: the policy (greedy)" in (out / f"{row['instance']}.sol").read_text()
        text = (out / f"{row['instance']}.polished.sol").read_text()
        assert ("pyvrp 0.2s polish" in text) == (float(row["polished_cost"]) < float(row["cost"]))
    a = next(r for r in rows if r["instance"] == "A-n32-k5")
    assert float(a["polished_cost"]) < float(a["cost"])  # an untrained policy is easy to improve
    summary = json.loads((out / "summary.json").read_text())
    assert summary["polish"] == "pyvrp:0.2" and summary["polish_improved"] >= 1
    r = call_module("launch.eval", "--checkpoint", str(checkpoint), "--instances", str(inst_dir), "--out",
                    str(tmp_path / "o2"), "--polish", "ortools:1")
    assert r.returncode == 2 and "--polish must be pyvrp:SECONDS" in r.stderr and not (tmp_path / "o2").exists()
    for bad in ("0", "some", "-3"):
        r = call_module("launch.eval", "--checkpoint", str(checkpoint), "--instances", str(inst_dir), "--out",
                        str(tmp_path / "o2"), "--fleet", bad)
        assert r.returncode == 2 and "--fleet must be file, none or a positive integer" in r.stderr
        assert len(r.stderr.strip().splitlines()) == 1 and not (tmp_path / "o2").exists()


def test_corrupt_checkpoint_is_not_overwritten(tmp_path: Path) -> None:
    bad = tmp_path / "ckpt.pt"
    bad.write_bytes(b"\x80garbage")
    r = run("-m", "launch.eval", "--checkpoint", str(bad), "--instances", "kool-cvrp20", "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "cannot read checkpoint" in r.stderr
    assert bad.read_bytes() == b"\x80garbage" and not (tmp_path / "o").exists()


def test_eval_suite_runner_on_small_sets(tmp_path: Path, data_dir: Path) -> None:
    """Two small instances of each set (a mini copy of the shared layout): every .sol re-reads with
    vrplib and re-costs with the validator, and gaps are measured against the shipped references."""
    import json
    import shutil

    import vrplib

    from common.vrp.files import read_instance
    from common.vrp.solution import check_solution, routes_to_actions
    from launch.eval import main as eval_main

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
            # the vehicles of the solution, of its fleet (the file's) and of the reference
            assert int(r["routes"]) == len(sol["routes"])
            assert r["fleet"] == ("" if fi.fleet is None else str(fi.fleet))
            ref_sol = root / kind / name / f"{r['instance']}.sol"
            want = str(len(vrplib.read_solution(str(ref_sol))["routes"])) if ref_sol.exists() else ""
            assert r["reference_routes"] == want
        summary = json.loads((out / name / "summary.json").read_text())
        more = sum(1 for r in rows if r["reference_routes"] and int(r["routes"]) > int(r["reference_routes"]))
        assert summary["more_routes_than_reference"] == more
        beyond = sum(1 for r in rows if r["fleet"] and int(r["routes"]) > int(r["fleet"]))
        assert summary["beyond_fleet"] == beyond and summary["fleet"] == "file"
        assert summary["bounded_fleet"] == (2 if kind == "CVRP" else 0)  # A and P state trucks, SET-1 not


def test_eval_says_what_it_does_not_model(tmp_path: Path, checkpoint: Path, data_dir: Path) -> None:
    """A route-duration limit and service times in the file: refused with one line, or with
    --ignore-unmodelled a warning, recorded in the summary; an SDVRP instance for a CVRP model: a
    warning; the summary names the checkpoint and the gateway settings; without --out the results
    go to runs/eval-<time> under the working directory."""
    import json

    text = (data_dir / "P-n16-k8.vrp").read_text()
    limited = text.replace("CAPACITY", "DISTANCE : 120\nSERVICE_TIME : 10\nCAPACITY", 1)
    assert limited != text
    inst = tmp_path / "inst"
    inst.mkdir()
    (inst / "P-n16-k8.vrp").write_text(limited)
    (inst / "SD1.vrp").write_bytes((data_dir / "SD1.vrp").read_bytes())
    r = run("-m", "launch.eval", "--checkpoint", str(checkpoint), "--instances", str(inst / "P-n16-k8.vrp"),
            "--reference", "none", cwd=tmp_path)
    assert r.returncode == 2 and "states DISTANCE (a route-length limit) and SERVICE_TIME" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not (tmp_path / "runs").exists()
    # in a folder (as in a suite) the file is skipped by name and the others are solved
    r = run("-m", "launch.eval", "--checkpoint", str(checkpoint), "--instances", str(inst), "--reference", "none",
            "--out", str(tmp_path / "folder"), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert re.search(r"^skipped P-n16-k8.vrp: .*states DISTANCE \(a route-length limit\)", r.stdout, re.M), r.stdout
    assert [p.name for p in (tmp_path / "folder").glob("*.sol")] == ["SD1.sol"]
    r = run("-m", "launch.eval", "--checkpoint", str(checkpoint), "--instances", str(inst), "--reference", "none",
            "--ignore-unmodelled", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "states DISTANCE (a route-length limit) and SERVICE_TIME" in r.stderr
    assert "trained on CVRP and some instances are SDVRP" in r.stderr
    (out,) = (tmp_path / "runs").glob("eval-*")
    with (out / "summary.csv").open() as f:
        rows = {row["instance"]: row for row in csv.DictReader(f)}
    assert "DISTANCE" in rows["P-n16-k8"]["unmodelled"] and rows["SD1"]["unmodelled"] == ""
    summary = json.loads((out / "summary.json").read_text())
    assert summary["instances_with_unmodelled_constraints"] == 1 and summary["model_problem"] == "cvrp"
    assert summary["checkpoint"] == str(checkpoint) and summary["qpu_gateway"] is None


def test_augmented_decoding_writes_valid_and_no_worse_routes(tmp_path: Path, checkpoint: Path,
                                                             data_dir: Path) -> None:
    """Unbounded (--fleet none: within a fleet the best-of decodes prefer a solution within it to
    a cheaper one beyond), each decode's best is no worse than the one it contains."""
    costs = {}
    for decode in ("greedy", "greedy-aug:8", "sample-aug:16", "multistart-aug:8", "greedy-aug:24"):
        out = tmp_path / decode.replace(":", "-")
        r = call_module("launch.eval", "--checkpoint", str(checkpoint), "--instances", str(data_dir / "A-n32-k5.vrp"),
                        "--decode", decode, "--reference", "none", "--fleet", "none", "--out", str(out))
        assert r.returncode == 0, r.stderr
        routes, stated = read_solution(out / "A-n32-k5.sol")
        costs[decode] = read_instance(data_dir / "A-n32-k5.vrp").cost(routes_to_actions(routes))
        assert costs[decode] == pytest.approx(stated)
    assert costs["greedy-aug:8"] <= costs["greedy"] + 1e-9
    assert costs["multistart-aug:8"] <= costs["greedy-aug:8"] + 1e-9
    r = call_module("launch.eval", "--checkpoint", str(checkpoint), "--instances", "kool-cvrp20", "--decode",
                    "multistart-aug:9", "--out", str(tmp_path / "bad"))
    assert r.returncode == 2 and "multistart-aug:A (A in 1..8)" in r.stderr
    r = call_module("launch.eval", "--checkpoint", str(checkpoint), "--instances", "kool-cvrp20", "--decode",
                    "sample-aug:12", "--out", str(tmp_path / "bad"))
    assert r.returncode == 2 and "multiple of 8" in r.stderr
    r = call_module("launch.eval", "--checkpoint", str(checkpoint), "--instances", "kool-cvrp20", "--decode",
                    "greedy-aug:12", "--out", str(tmp_path / "bad"))
    assert r.returncode == 2 and "greedy-aug:A (A in 1..8, or a multiple of 8 up to 256" in r.stderr


def _vrp(name: str, coords: list[tuple[float, float]], demand: list[int], capacity: int) -> str:
    nodes = "\n".join(f"{i + 1} {x} {y}" for i, (x, y) in enumerate(coords))
    dem = "\n".join(f"{i + 1} {d}" for i, d in enumerate(demand))
    return (f"NAME : {name}\nTYPE : CVRP\nDIMENSION : {len(coords)}\nEDGE_WEIGHT_TYPE : EUC_2D\n"
            f"CAPACITY : {capacity}\nNODE_COORD_SECTION\n{nodes}\nDEMAND_SECTION\n{dem}\nDEPOT_SECTION\n1\n-1\nEOF\n")


def test_a_folder_of_hostile_files_beside_good_ones(tmp_path: Path, checkpoint: Path, data_dir: Path) -> None:
    """Good files solved (a valid .sol each); files that do not read refused by name at the start;
    a file that reads but would decode for long (5,000 customers, one trip each) refused by name
    when its decoding passes --time-limit; the good files after it still solved."""
    import random

    inst = tmp_path / "inst"
    inst.mkdir()
    for name in ("P-n16-k8.vrp", "SD1.vrp"):
        (inst / name).write_bytes((data_dir / name).read_bytes())
    rng = random.Random(0)
    big = [(rng.randrange(1000), rng.randrange(1000)) for _ in range(5001)]
    (inst / "A-big.vrp").write_text(_vrp("big", big, [0] + [1] * 5000, 1))
    (inst / "B-nan.vrp").write_text(_vrp("nan", [(0, 0), (1, 1)], [0, 1], 10).replace("DIMENSION : 2",
                                                                                      "DIMENSION : nan"))
    (inst / "C-far.vrp").write_text(_vrp("far", [(0, 0), (1e308, 1)], [0, 1], 10))
    (inst / "D-heavy.vrp").write_text(_vrp("heavy", [(0, 0), (1, 1)], [0, 10 ** 9], 1))
    out = tmp_path / "out"
    r = run("-m", "launch.eval", "--checkpoint", str(checkpoint), "--instances", str(inst), "--reference", "none",
            "--time-limit", "1", "--out", str(out), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    skipped = dict(re.findall(r"^skipped (\S+?): (.*)$", r.stdout, re.M))
    assert set(skipped) == {"A-big.vrp", "B-nan.vrp", "C-far.vrp", "D-heavy.vrp"}, r.stdout
    assert skipped["A-big.vrp"] == "over the time limit of 1 s"
    assert sorted(p.name for p in out.glob("*.sol")) == ["P-n16-k8.sol", "SD1.sol"]
    for name in ("P-n16-k8", "SD1"):
        fi = read_instance(inst / f"{name}.vrp")
        routes, cost = read_solution(out / f"{name}.sol")
        assert fi.cost(routes_to_actions(routes)) == pytest.approx(cost)
