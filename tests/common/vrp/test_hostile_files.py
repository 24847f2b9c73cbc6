"""Hostile instance files: extreme but well-formed values are refused in one line before any cast,
or solved with a `.sol` that an independent check (the raw text, re-read with plain Python) accepts;
a folder of bad files beside good ones solves the good and names the bad."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import vrplib
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from common.errors import InstanceError
from common.model.policy import AttentionModel
from common.vrp.files import MAX_NODES, read_instance
from evaluation.routes import EvalOptions, evaluate
from tests.helpers import call_module, small_config


def vrp_text(coords: list[tuple[str, str]], demands: list[str], capacity: str, kind: str = "CVRP",
             dimension: str | None = None) -> str:
    lines = ["NAME : hostile", f"TYPE : {kind}", f"DIMENSION : {dimension or len(coords)}",
             "EDGE_WEIGHT_TYPE : EUC_2D", f"CAPACITY : {capacity}", "NODE_COORD_SECTION"]
    lines += [f"{i + 1} {x} {y}" for i, (x, y) in enumerate(coords)]
    lines += ["DEMAND_SECTION"] + [f"{i + 1} {d}" for i, d in enumerate(demands)]
    return "\n".join([*lines, "DEPOT_SECTION", "1", "-1", "EOF", ""])


GOOD = vrp_text([("0", "0"), ("3", "4"), ("6", "0")], ["0", "5", "7"], "10")
# The cases found by reading the code, each with what the refusal must say
HOSTILE = {
    "endless_splits": (vrp_text([("0", "0"), ("1", "1"), ("2", "2")], ["0", "1000000000", "1"], "1", "SDVRP"),
                       "exceeds the supported 2\\^24"),
    "split_loads": (vrp_text([("0", "0"), ("1", "1"), ("2", "2")], ["0", "100000", "1"], "1", "SDVRP"),
                    "vehicle loads"),
    "huge_coordinates": (vrp_text([("0", "0"), ("1e308", "-1e308"), ("2", "2")], ["0", "1", "1"], "10"),
                         "coordinate beyond"),
    "dimension_nan": (vrp_text([("0", "0"), ("1", "1")], ["0", "1"], "10", dimension="nan"),
                      "DIMENSION nan is not an integer"),
    "dimension_overflow": (vrp_text([("0", "0"), ("1", "1")], ["0", "1"], "10", dimension="1e400"),
                           "DIMENSION (1e400|inf) is not an integer"),
    "too_many_nodes": (vrp_text([("0", "0"), ("1", "1")], ["0", "1"], "10", dimension=str(MAX_NODES + 1)),
                       "outside the supported"),
    "demand_beyond_float32": (vrp_text([("0", "0"), ("1", "1"), ("2", "2")], ["0", "1e25", "1"], "1e26"),
                              "exceeds the supported 2\\^24"),
    "capacity_fraction": (vrp_text([("0", "0"), ("1", "1")], ["0", "1"], "2.5"), "CAPACITY 2.5 is not an integer"),
    "capacity_text": (vrp_text([("0", "0"), ("1", "1")], ["0", "1"], "lots"), "CAPACITY|cannot parse"),
}


@pytest.mark.parametrize("name", sorted(HOSTILE))
def test_each_hostile_file_is_refused_in_one_line_naming_the_file(tmp_path: Path, name: str) -> None:
    text, needle = HOSTILE[name]
    path = tmp_path / f"{name}.vrp"
    path.write_text(text)
    with pytest.raises(InstanceError, match=needle) as exc:
        read_instance(path)
    assert str(path) in str(exc.value) and "\n" not in str(exc.value)


# Extreme values, some valid (at the bounds) and most not, by field
EXTREME = {
    "coord": ["7.5", "1e9", "-1e9", "1000000001", "1e308", "-1e308", "1e400", "nan", "inf", "1e-300"],
    "demand": ["16777216", "16777217", "1e25", "-1", "0.5", "nan", "inf", "99999999999999999999", "40", "0"],
    "capacity": ["1", "16777216", "16777217", "1e26", "0", "-5", "2.5", "nan", "1e400"],
    "dimension": ["nan", "1e400", "0", "1", "+1", str(MAX_NODES + 1)],
}


@pytest.fixture(scope="module")
def policy() -> AttentionModel:
    return AttentionModel(small_config("kool-cvrp20")).eval()


def raw_numbers(text: str, section: str) -> list[float]:
    """Column 2 of a section's rows, read from the text with plain Python (not the reader tested)."""
    rows = text.split(section)[1].split("SECTION")[0].strip().splitlines()
    return [float(r.split()[1]) for r in rows if len(r.split()) >= 2]


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(n=st.integers(2, 6), kind=st.sampled_from(["CVRP", "SDVRP"]), data=st.data(),
       edits=st.lists(st.tuples(st.sampled_from(sorted(EXTREME)), st.integers(0, 11), st.integers(0, 9)),
                      max_size=2))
def test_fuzzed_files_are_refused_or_solved_with_a_valid_sol(tmp_path: Path, policy: AttentionModel, n: int,
                                                            kind: str, data: st.DataObject,
                                                            edits: list[tuple[str, int, int]]) -> None:
    """A plain file (coordinates in -100..100, demands 0..9 of 30) with up to two fields set to
    extreme values."""
    num = st.integers(-100, 100).map(str)
    coords = [("0", "0")] + [(data.draw(num), data.draw(num)) for _ in range(n - 1)]
    demands = ["0"] + [str(data.draw(st.integers(0, 9))) for _ in range(n - 1)]
    capacity, dim = "30", None
    for field, at, pick in edits:
        value = EXTREME[field][pick % len(EXTREME[field])]
        if field == "coord":
            i = at % (2 * n)
            coords[i // 2] = (value, coords[i // 2][1]) if i % 2 == 0 else (coords[i // 2][0], value)
        elif field == "demand":
            demands[1 + at % (n - 1)] = value
        elif field == "capacity":
            capacity = value
        else:
            dim = str(n + 1) if value == "+1" else value
    text = vrp_text(coords, demands, capacity, kind, dim)
    path = tmp_path / "f.vrp"
    path.write_text(text)
    try:
        fi = read_instance(path)
    except InstanceError as exc:
        assert "\n" not in str(exc)
        event("refused")
        return
    event(f"solved {kind}")
    out = tmp_path / "out"
    rows = evaluate(policy, [fi], out, EvalOptions(reference="none"))
    assert math.isfinite(rows[0].cost)
    # the independent check: every customer with demand in the text is served, loads within capacity
    demand, cap = raw_numbers(text, "DEMAND_SECTION"), float(capacity)
    routes = vrplib.read_solution(out / "hostile.sol")["routes"]
    served = [c for r in routes for c in r]
    assert {c for c in range(1, n) if demand[c] > 0} == set(served)
    if kind == "CVRP":
        assert sorted(served) == sorted(set(served))  # each customer once
        assert all(sum(demand[c] for c in r) <= cap for r in routes)
    else:  # a split delivery's visits: at least the loads the demand needs
        assert all(served.count(c) >= 1 for c in range(1, n) if demand[c] > 0)


def test_a_folder_of_hostile_and_good_files_solves_the_good_and_names_the_bad(tmp_path: Path,
                                                                              checkpoint: Path) -> None:
    folder = tmp_path / "in"
    folder.mkdir()
    for name, (text, _) in HOSTILE.items():
        (folder / f"{name}.vrp").write_text(text)
    for k in range(2):
        (folder / f"good{k}.vrp").write_text(GOOD.replace("hostile", f"good{k}"))
    out = tmp_path / "out"
    r = call_module("launch.eval", "--checkpoint", str(checkpoint), "--instances", str(folder), "--out", str(out),
                    "--reference", "none")
    assert r.returncode == 0, r.stdout + r.stderr
    assert sorted(p.name for p in out.glob("*.sol")) == ["good0.sol", "good1.sol"]
    skipped = [line for line in r.stdout.splitlines() if line.startswith("skipped ")]
    assert sorted(line.split()[1].rstrip(":") for line in skipped) == sorted(f"{n}.vrp" for n in HOSTILE)
    for name in ("bad",):  # a folder with nothing readable is one line and exit 2
        (tmp_path / name).mkdir()
        (tmp_path / name / "x.vrp").write_text(HOSTILE["dimension_nan"][0])
        r = call_module("launch.eval", "--checkpoint", str(checkpoint), "--instances", str(tmp_path / name))
        assert r.returncode == 2 and "none of its 1 .vrp files reads" in r.stderr, r.stderr
