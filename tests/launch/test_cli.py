"""`qroute`: one command whose subcommands run the `python -m` entry points' own code."""

from __future__ import annotations

import importlib
import tomllib
from pathlib import Path

import pytest

from launch import cli

ROOT = Path(__file__).resolve().parents[2]


def test_the_console_script_is_declared_and_lists_every_subcommand_in_one_line(capsys: pytest.CaptureFixture) -> None:
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts == {"qroute": "launch.cli:main"}
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out.splitlines()
    listed = [ln.split()[0] for ln in out if ln.startswith("  ")]
    assert listed == list(cli.SUBCOMMANDS)  # each once, one line each
    for name, (module, _) in cli.SUBCOMMANDS.items():
        assert callable(importlib.import_module(module).main), name


@pytest.mark.parametrize("name", [n for n in cli.SUBCOMMANDS if n != "view"])
def test_each_subcommand_is_its_modules_parser(name: str, capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit) as exc:
        cli.main([name, "--help"])
    assert exc.value.code == 0
    module = cli.SUBCOMMANDS[name][0].removesuffix(".__main__")
    assert f"python -m {module}" in capsys.readouterr().out  # the module's own parser answered


def test_errors_are_the_modules_one_line_and_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert cli.main(["eval", "--checkpoint", str(tmp_path / "none"), "--instances", "paper"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: checkpoint not found: {tmp_path / 'none'}"]
    assert cli.main(["nope"]) == 2 and "no subcommand 'nope'" in capsys.readouterr().err
    assert cli.main(["view", str(tmp_path)]) == 2  # a folder without a recording
    assert "no Rerun recording" in capsys.readouterr().err
