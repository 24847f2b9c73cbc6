"""The docs are input too: every relative link and every repository path a page names exists, and
no page points outside the repository (`../shared`, a `DESIGN.md` that is not here)."""

from __future__ import annotations

import re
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


def test_code_paths_named_in_the_readme_exist() -> None:
    """`path/to/file.py` (and .toml, .json, .csv, .md) in backticks: each exists in the repository."""
    text = (ROOT / "README.md").read_text()
    named = set(re.findall(r"`((?:common|learner|actors|qpu_gateway|launch|benchmarks|tests|docs|scripts|"
                           r"pretrained|studies)/[\w./-]+\.(?:py|toml|json|json5|csv|md|png|sh))`", text))
    missing = sorted(p for p in named if not (ROOT / p).exists())
    assert not missing, f"README.md names missing files {missing}"
