"""evaluation/routes.py: the .sol file names an instance's name gives."""

from __future__ import annotations

from pathlib import Path

from evaluation.routes import sol_path


def test_sol_names_never_leave_the_output_folder(tmp_path: Path) -> None:
    used: set[str] = set()
    out = tmp_path / "out"
    out.mkdir()
    names = [sol_path(out, name, used).name
             for name in ("../../x", "/etc/passwd", ".hidden", "a b\nc", "X-n101-k25", "X-n101-k25", "", "..", "é")]
    assert names == ["_.._x.sol", "_etc_passwd.sol", "hidden.sol", "a_b_c.sol", "X-n101-k25.sol", "X-n101-k25-1.sol",
                     "instance.sol", "instance-1.sol", "_.sol"]
