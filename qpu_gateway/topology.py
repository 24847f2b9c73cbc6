"""Chips: usable qubits, and on each edge the two-qubit gates it offers.

Sources: a QCS instruction-set architecture (ISA) JSON such as `Aspen-8-ISA.json` (a qubit is
usable when the ISA lists RX, RZ and MEASURE on it, an edge when both ends are usable and the
ISA lists CZ or XY on it -- dead qubits and missing gates are respected); a square lattice like
Ankaa's; a line; or a user's JSON (`{"qubits": [...], "edges": [[a, b, ["CZ"]], ...]}`) or edge
list (`a b [GATE ...]` per line).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from common.errors import ConfigError

TWO_QUBIT_GATES = ("CZ", "XY")


@dataclass
class Chip:
    name: str
    qubits: frozenset[int]
    gates: dict[tuple[int, int], frozenset[str]] = field(default_factory=dict)  # edge (a < b) -> {CZ, XY}

    def __post_init__(self) -> None:
        self.gates = {(min(a, b), max(a, b)): frozenset(g) for (a, b), g in self.gates.items()
                      if a in self.qubits and b in self.qubits and a != b and g}
        self._adj: dict[int, set[int]] = {q: set() for q in self.qubits}
        for a, b in self.gates:
            self._adj[a].add(b)
            self._adj[b].add(a)

    @property
    def edges(self) -> list[tuple[int, int]]:
        return sorted(self.gates)

    def neighbours(self, q: int) -> set[int]:
        return self._adj[q]

    def has_edge(self, a: int, b: int) -> bool:
        return (min(a, b), max(a, b)) in self.gates

    def edge_gates(self, a: int, b: int) -> frozenset[str]:
        return self.gates.get((min(a, b), max(a, b)), frozenset())

    def describe(self) -> str:
        both = sum(1 for g in self.gates.values() if len(g) == 2)
        return (f"{self.name}: {len(self.qubits)} usable qubits, {len(self.gates)} edges "
                f"({both} with CZ and XY, {sum(1 for g in self.gates.values() if g == {'CZ'})} CZ only, "
                f"{sum(1 for g in self.gates.values() if g == {'XY'})} XY only)")


def from_isa(path: str | Path) -> Chip:
    """A chip from a QCS ISA JSON (`architecture` + `instructions` with sites)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
        nodes = {int(n["node_id"]) for n in data["architecture"]["nodes"]}
        sites: dict[str, set[tuple[int, ...]]] = {}
        for ins in data["instructions"]:
            sites.setdefault(str(ins["name"]).upper(), set()).update(
                tuple(int(x) for x in s["node_ids"]) for s in ins["sites"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ConfigError(f"{path}: not a QCS ISA file ({type(exc).__name__}: {exc})") from None

    def one(name: str) -> set[int]:
        return {s[0] for s in sites.get(name, set()) if len(s) == 1}

    usable = nodes & one("RX") & one("RZ") & one("MEASURE")
    gates: dict[tuple[int, int], set[str]] = {}
    for g in TWO_QUBIT_GATES:
        for s in sites.get(g, set()):
            if len(s) == 2:
                gates.setdefault((min(s), max(s)), set()).add(g)
    return Chip(str(data.get("name", path.stem)), frozenset(usable), {k: frozenset(v) for k, v in gates.items()})


def square_lattice(rows: int, cols: int, gates: tuple[str, ...] = ("CZ", "XY"), name: str | None = None) -> Chip:
    """A rows x cols grid, qubit r * cols + c, nearest-neighbour couplers (Ankaa-like: 84 = 7 x 12)."""
    if rows < 1 or cols < 1:
        raise ConfigError("a lattice needs rows, cols >= 1")
    qs = frozenset(range(rows * cols))
    edges = {}
    for r in range(rows):
        for c in range(cols):
            q = r * cols + c
            if c + 1 < cols:
                edges[(q, q + 1)] = frozenset(gates)
            if r + 1 < rows:
                edges[(q, q + cols)] = frozenset(gates)
    return Chip(name or f"square-{rows}x{cols}", qs, edges)


def line(n: int, gates: tuple[str, ...] = ("CZ",)) -> Chip:
    if n < 1:
        raise ConfigError("a line needs n >= 1")
    return Chip(f"line-{n}", frozenset(range(n)), {(i, i + 1): frozenset(gates) for i in range(n - 1)})


def from_user(path: str | Path) -> Chip:
    """A user's chip: JSON {"qubits": [...], "edges": [[a, b] or [a, b, [gates]]]} or an edge list."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: {exc.strerror}") from None
    edges: dict[tuple[int, int], frozenset[str]] = {}
    qubits: set[int] = set()
    try:
        if text.lstrip().startswith("{"):
            data = json.loads(text)
            if "architecture" in data:
                return from_isa(path)
            for e in data["edges"]:
                a, b = int(e[0]), int(e[1])
                g = frozenset(str(x).upper() for x in (e[2] if len(e) > 2 else ["CZ"]))
                edges[(a, b)] = g
            qubits = {int(q) for q in data.get("qubits", [q for e in edges for q in e])}
        else:
            for k, raw in enumerate(text.splitlines(), 1):
                ln = raw.split("#")[0].split()
                if not ln:
                    continue
                if len(ln) < 2:
                    raise ValueError(f"line {k}: expected 'a b [GATE ...]'")
                a, b = int(ln[0]), int(ln[1])
                edges[(a, b)] = frozenset(x.upper() for x in ln[2:]) or frozenset({"CZ"})
                qubits |= {a, b}
    except (ValueError, KeyError, TypeError, IndexError) as exc:
        raise ConfigError(f"{path}: bad chip description ({exc})") from None
    bad = {g for gs in edges.values() for g in gs} - set(TWO_QUBIT_GATES)
    if bad:
        raise ConfigError(f"{path}: unknown two-qubit gates {sorted(bad)} (CZ or XY)")
    return Chip(path.stem, frozenset(qubits), edges)


def chip_coords(chip: Chip) -> dict[int, tuple[float, float]]:
    """2D positions for drawing: Aspen octagons (qubit 10 r + k on ring r), lattices on their grid,
    anything else on a circle."""
    import math

    qs = sorted(chip.qubits)
    if chip.name.lower().startswith("aspen"):
        # ring r's qubits 1, 2 couple to ring r+1's 6, 5: put them on facing sides
        return {q: (3.0 * (q // 10) + math.cos(-(q % 10 - 1.5) * math.pi / 4),
                    math.sin(-(q % 10 - 1.5) * math.pi / 4)) for q in qs}
    if chip.name.startswith("square-"):
        cols = int(chip.name.split("x")[1])
        return {q: (float(q % cols), -float(q // cols)) for q in qs}
    if chip.name.startswith("line-"):
        return {q: (float(q), 0.0) for q in qs}
    n = max(1, len(qs))
    return {q: (math.cos(2 * math.pi * k / n) * n / 6, math.sin(2 * math.pi * k / n) * n / 6) for k, q in enumerate(qs)}


def load_chip(spec: str) -> Chip:
    """`aspen-8` (the shared ISA), `square:RxC`, `line:N`, or a path to an ISA / JSON / edge list."""
    s = spec.strip()
    low = s.lower()
    if low in ("aspen-8", "aspen8"):
        return from_isa(ASPEN8)
    if low.startswith("square:"):
        try:
            r, c = (int(x) for x in low.split(":", 1)[1].split("x"))
        except ValueError:
            raise ConfigError(f"bad lattice {spec!r} (e.g. square:7x12)") from None
        return square_lattice(r, c)
    if low.startswith("line:"):
        try:
            return line(int(low.split(":", 1)[1]))
        except ValueError:
            raise ConfigError(f"bad line {spec!r} (e.g. line:12)") from None
    if Path(s).is_file():
        return from_user(s)
    raise ConfigError(f"unknown chip {spec!r}: aspen-8, square:RxC, line:N or a file")


# Rigetti's Aspen-8 ISA from Cirq's cirq-rigetti test fixtures (Apache-2.0; provenance in common/data/README.md)
ASPEN8 = Path(__file__).resolve().parent / "chips" / "Aspen-8-ISA.json"
