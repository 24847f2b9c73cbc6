"""The house's rooms: `common/` imports no role, the roles never import one another, and no two
modules import each other, directly or around a circle (imports inside functions count)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("common", "learner", "actors", "qpu_gateway", "launch", "evaluation", "supervision", "experiments")
ROLES = ("learner", "actors", "qpu_gateway")


def _module(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """module -> the project's modules it imports (a package import counts as its __init__)."""
    files = {_module(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}
    graph: dict[str, set[str]] = {m: set() for m in files}
    for mod, path in files.items():
        for node in ast.walk(ast.parse(path.read_text())):
            names: list[str] = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
                names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            graph[mod] |= {n for n in names if n in files and n != mod}
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                return stack[stack.index(n):] + [n]
            if n not in state and (found := visit(n)):
                return found
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state and (found := visit(m)):
            return found
    return None


def test_no_module_imports_itself_around_a_circle() -> None:
    assert _cycle(import_graph()) is None, " -> ".join(_cycle(import_graph()) or [])


def test_a_circle_would_be_found() -> None:
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_common_imports_no_role_and_roles_not_one_another() -> None:
    wrong = []
    for mod, deps in import_graph().items():
        top = mod.split(".")[0]
        for dep in deps:
            other = dep.split(".")[0]
            if top == "common" and other != "common":
                wrong.append(f"{mod} -> {dep}")
            if top in ROLES and other in ROLES and other != top:
                wrong.append(f"{mod} -> {dep}")
    assert not wrong, wrong


def test_no_module_edits_sys_path() -> None:
    """Everything imports as installed (`pip install -e .`) or from the repository's root
    (`python -m benchmarks.NAME`, the tests): no file puts a folder on the path itself."""
    files = [p for top in (*PACKAGES, "benchmarks", "tests", "scripts") for p in (ROOT / top).rglob("*.py")]
    edits = [str(p.relative_to(ROOT)) for p in files
             if "sys.path.insert" in p.read_text() or "sys.path.append" in p.read_text()]
    assert edits == [p for p in edits if p == "tests/test_structure.py"], edits


def test_test_modules_share_only_the_helpers() -> None:
    """A test module imports no other test module: what tests share is in tests/helpers.py (and the
    learning tests' harness, tests/learning.py)."""
    wrong = []
    for path in (ROOT / "tests").rglob("test_*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if (isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("tests.")
                    and node.module not in ("tests.helpers", "tests.learning")):
                wrong.append(f"{path.relative_to(ROOT)} imports {node.module}")
    assert not wrong, wrong


def test_launch_holds_command_lines_only() -> None:
    """launch/ is parsers and `main`s: no class, and every function a `main`, a parser (or the help
    text it prints), or a reading of the parsed arguments (first parameter `args` or `argv`); no
    code outside launch/ and the tests imports it (what a command line does lives in a library)."""
    wrong = []
    for path in (ROOT / "launch").glob("*.py"):
        for node in ast.parse(path.read_text()).body:
            if isinstance(node, ast.ClassDef):
                wrong.append(f"{path.name}: class {node.name}")
            if isinstance(node, ast.FunctionDef):
                first = node.args.args[0].arg if node.args.args else None
                if node.name not in ("main", "build_parser", "usage", "_shown") and first not in ("args", "argv"):
                    wrong.append(f"{path.name}: {node.name}")
    outside = [top for top in (*PACKAGES, "benchmarks", "scripts") if top != "launch"]
    for path in [p for top in outside for p in (ROOT / top).rglob("*.py")]:
        for node in ast.walk(ast.parse(path.read_text())):
            names = [node.module or ""] if isinstance(node, ast.ImportFrom) else \
                [a.name for a in node.names] if isinstance(node, ast.Import) else []
            wrong += [f"{path.relative_to(ROOT)} imports {n}" for n in names if n.split(".")[0] == "launch"]
    assert not wrong, wrong


def test_the_services_classes_stay_small() -> None:
    """No class in qpu_gateway/ or actors/ above 250 lines or 10 public methods, and no constructor
    in the project above 7 parameters but the ones listed (each with a reason to be looked at)."""
    big, wide = [], []
    for path in [p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")]:
        for node in ast.walk(ast.parse(path.read_text())):
            where = f"{path.relative_to(ROOT)}:{getattr(node, 'name', '')}"
            if isinstance(node, ast.ClassDef) and path.relative_to(ROOT).parts[0] in ("qpu_gateway", "actors"):
                public = [f for f in node.body if isinstance(f, ast.FunctionDef) and not f.name.startswith("_")]
                if (node.end_lineno or 0) - node.lineno + 1 > 250 or len(public) > 10:
                    big.append(where)
            if (isinstance(node, ast.FunctionDef) and node.name == "__init__"
                    and len(node.args.args) - 1 + len(node.args.kwonlyargs) > 7):
                wide.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    assert not big, big
    assert sorted({w.split(":")[0] for w in wide}) == sorted(WIDE_CONSTRUCTORS), wide  # none new, none fixed unsaid


# constructors still above 7 parameters (issue 39's target: none)
WIDE_CONSTRUCTORS: tuple[str, ...] = ()
