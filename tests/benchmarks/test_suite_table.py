"""benchmarks/suite.py's table: which target each decode is held to, and the vehicle counts."""

from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def load_suite():
    spec = importlib.util.spec_from_file_location("suite_bench", ROOT / "benchmarks" / "suite.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def row(s: str, decode: str, gap: float, routes: int, ref: str = "", fleet: str = "") -> dict[str, str]:
    return {"set": s, "decode": decode, "instance": f"{s}-1", "n": "100", "gap_pct": str(gap), "time_s": "0.1",
            "routes": str(routes), "reference_routes": ref, "fleet": fleet}


def test_polished_figures_meet_the_polish_target_not_the_augmented_one() -> None:
    """X's polished figure is held to 3 % (not the augmented greedy's 12 %); A's polished has no target."""
    suite = load_suite()
    pol = "greedy-aug:8 + pyvrp:1 polish"
    assert [suite.target_kind(d) for d in ("greedy", "greedy-aug:8", pol, "sample:128", "greedy-aug:64",
                                           "multistart-aug:8")] == \
        [None, "greedy-aug", "polished", None, None, None]
    rows = [row("X", "greedy-aug:8", 11.5, 10), row("X", pol, 4.0, 10),
            row("A", "greedy-aug:8", 9.0, 6, ref="5", fleet="5"), row("A", pol, 0.2, 5, ref="5", fleet="5")]
    lines = suite.table(rows, ["greedy-aug:8", pol])
    missed = next(line for line in lines if line.startswith("targets missed"))
    assert "X greedy-aug:8:" not in missed and f"X {pol}: 4.00 % > 3 %" in missed
    assert "A greedy-aug:8: 9.00 % > 8 %" in missed and f"A {pol}" not in missed
    a_line = next(line for line in lines if line.startswith("| A |"))
    assert a_line.endswith("0.20 %, 0.100 s |")  # no target mark on A's polished figure
    assert "greedy-aug:8 1 of 1" in next(line for line in lines if "than their reference" in line)
    assert f"greedy-aug:8 1 of 1; {pol} 0 of 1" in next(line for line in lines if "beyond the fleet" in line)


def test_bad_decode_counts_are_refused_in_one_line(capsys) -> None:
    """A rotation count outside 2..32 (or 0) is refused before anything runs."""
    suite = load_suite()
    for bad in ("1", "33", "-2"):
        assert suite.main(["--checkpoint", "none", "--suite", "cvrplib", "--rotations", bad]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "--rotations 0 or in 2..32" in err
