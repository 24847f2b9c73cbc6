"""experiments/suite.py's table: which target each decode is held to, and the vehicle counts."""

from __future__ import annotations

from experiments import suite


def row(s: str, decode: str, gap: float, routes: int, ref: str = "", fleet: str = "") -> dict[str, str]:
    return {"set": s, "decode": decode, "instance": f"{s}-1", "n": "100", "gap_pct": str(gap), "time_s": "0.1",
            "routes": str(routes), "reference_routes": ref, "fleet": fleet}


def test_polished_figures_meet_the_polish_target_not_the_augmented_one() -> None:
    """X's polished figure is held to 3 % (not the augmented greedy's 12 %); A's polished has no target."""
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
    for bad in ("1", "33", "-2"):
        assert suite.main(["--checkpoint", "none", "--suite", "cvrplib", "--rotations", bad]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "--rotations 0 or in 2..32" in err


def test_gaps_by_route_length_bin_by_the_reference_customers_per_route(tmp_path, capsys) -> None:
    """Instances fall in the bin of n / reference routes ([low, high)); each cell is the mean gap of
    its decode there; rows without reference routes are left out; --from-csv prints the same."""

    def r(inst: str, n: int, ref: int | str, decode: str, gap: float) -> dict[str, str]:
        return {**row("X", decode, gap, 1, ref=str(ref)), "instance": inst, "n": str(n)}

    rows = [r("a", 100, 20, "greedy", 4.0), r("a", 100, 20, "greedy-aug:8", 3.0),  # 5 per route
            r("b", 60, 10, "greedy", 6.0), r("b", 60, 10, "greedy-aug:8", 5.0),  # 6: the second bin
            r("c", 90, 10, "greedy", 8.0), r("c", 90, 10, "greedy-aug:8", 7.0),  # 9
            r("d", 120, 6, "greedy", 20.0),  # 20 per route; no greedy-aug:8 row
            r("e", 100, "", "greedy", 99.0), r("f", 100, 0, "greedy", 98.0)]  # no reference routes
    lines = suite.by_route_length(rows, ["greedy", "greedy-aug:8"])
    assert lines[2:] == ["| 0–6 | 1 | 4.00 % | 3.00 % |", "| 6–10 | 2 | 7.00 % | 6.00 % |",
                         "| ≥ 15 | 1 | 20.00 % |  |"]
    assert suite.by_route_length(rows[-2:], ["greedy"]) == []
    path = tmp_path / "s.csv"
    with path.open("w", newline="") as f:
        w = suite.csv.DictWriter(f, suite.FIELDS, extrasaction="ignore")
        w.writeheader()
        w.writerows({**x, "suite": "cvrplib", "cost": "1", "reference": "1", "reference_source": "t"} for x in rows)
    assert suite.main(["--from-csv", str(path)]) == 0
    out = capsys.readouterr().out
    assert "| 6–10 | 2 | 7.00 % | 6.00 % |" in out and "| X | 6 |" in out
    path.write_text("suite,set\ncvrplib,X\n")
    assert suite.main(["--from-csv", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "cannot read" in err
