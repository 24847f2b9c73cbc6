"""The docs are input too: every relative link and every repository path a page names exists, no
page points outside the repository (`../shared`, a `DESIGN.md` that is not here), the README stays
a page a newcomer reads in minutes, and every command it shows parses: its subcommand exists and
each option it passes is one the entry point's `--help` lists."""

from __future__ import annotations

import contextlib
import importlib
import importlib.util
import io
import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PAGES = sorted([ROOT / "README.md", *(ROOT / "docs").rglob("*.md")])
LINK = re.compile(r"\]\(([^)\s]+)\)")  # [text](target)
OUTSIDE = re.compile(r"\.\./shared|(?<![\w/.-])DESIGN\.md")


def _links(page: Path) -> list[str]:
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)  # code blocks: commands, not links
    return [t for t in LINK.findall(text) if not re.match(r"[a-z]+:", t) and not t.startswith("#")]


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves(page: Path) -> None:
    missing = [t for t in _links(page) if not (page.parent / t.split("#")[0]).exists()]
    assert not missing, f"{page.relative_to(ROOT)}: links to missing files {missing}"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_page_points_outside_the_repository(page: Path) -> None:
    hits = [m.group(0) for m in OUTSIDE.finditer(page.read_text())]
    assert not hits, f"{page.relative_to(ROOT)} names {hits}"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_code_paths_named_on_a_page_exist(page: Path) -> None:
    """`path/to/file.py` (and .toml, .json, .csv, .md, ...) in backticks, from the repository's root:
    each exists."""
    named = set(re.findall(r"`((?:common|learner|actors|qpu_gateway|launch|benchmarks|tests|docs|scripts|"
                           r"pretrained|studies|evaluation|supervision|experiments)/[\w./-]+\.(?:py|toml|json|json5|csv|md|png|sh|vrp|sol))`",
                           page.read_text()))
    missing = sorted(p for p in named if not (ROOT / p).exists())
    assert not missing, f"{page.relative_to(ROOT)} names missing files {missing}"


def test_the_readme_is_a_page_not_a_notebook() -> None:
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 250 and len(text) <= 20_000, (len(text.splitlines()), len(text))
    assert not re.search(r"\bsession\b", text, flags=re.I)  # the project speaks of commits and machines


def _commands(page: Path) -> list[tuple[str, list[str]]]:
    """(module, arguments) of each `qroute ...` and `python -m ...` line in a page's code blocks;
    `$VAR` words (a shell variable holding options shown beside) are left out."""
    from launch.cli import SUBCOMMANDS

    out = []
    for block in re.findall(r"```\n(.*?)```", page.read_text(), flags=re.S):
        for line in block.replace("\\\n", " ").splitlines():  # continued lines joined
            if not re.match(r"\s*(qroute|python -m) ", line):
                continue
            argv = [w for w in shlex.split(line, comments=True) if not w.startswith("$")]
            if argv[:1] == ["qroute"]:
                name = argv[1] if len(argv) > 1 else "--help"
                module = SUBCOMMANDS[name][0] if name in SUBCOMMANDS else f"no subcommand {name}"
                out.append((module, argv[2:]))
            elif argv[:2] == ["python", "-m"]:  # a package runs its __main__
                package = importlib.util.find_spec(argv[2]).submodule_search_locations is not None
                out.append((argv[2] + ".__main__" if package else argv[2], argv[3:]))
    return out


def _help(module: str) -> str:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), pytest.raises(SystemExit) as exc:
        importlib.import_module(module).main(["--help"])
    assert exc.value.code == 0, module
    return buf.getvalue()


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_command_on_a_page_parses(page: Path) -> None:
    """Each `qroute` / `python -m` command a page's code blocks show names a subcommand, and every
    option it passes is listed by that entry point's `--help` (which runs)."""
    commands = _commands(page)
    assert page.name != "README.md" or len(commands) >= 20
    wrong = []
    for module, args in commands:
        if module.startswith("no subcommand"):
            wrong.append(module)
            continue
        if module == "launch.cli":  # `qroute view RUN`: a path, no options
            continue
        listed = set(re.findall(r"--[\w-]+", _help(module)))
        wrong += [f"{module}: {a.split('=')[0]}" for a in args
                  if a.startswith("--") and a.split("=")[0] not in listed]
    assert not wrong, f"options the entry points do not list: {wrong}"
