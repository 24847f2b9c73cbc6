"""Chips: usable qubits, on each edge the two-qubit gates it offers, and the calibration.

Sources: a QCS instruction-set architecture (ISA) JSON such as `Aspen-8-ISA.json`, parsed with
qcs-sdk's ISA types (`qcs_sdk.qpu.isa`, installed with pyquil): a qubit is usable when the ISA
lists RX, RZ and MEASURE on it, an edge when both ends are usable and the ISA lists CZ or XY on
it (dead qubits and missing gates are respected); every characteristic the ISA carries is kept:
per qubit `fRO` (readout), `fAR` (active reset), `fRB` (randomized benchmarking) and
`fRB_simultaneous` (all qubits benchmarked at once), per edge `fCZ` and `fXY`, each with its
`_error` when given. Also: a square lattice like Ankaa's; a line (both uncalibrated); or a user's
JSON (`{"qubits": [q or {"id": q, "fRO": ..., "fRB": ..., "fAR": ...}, ...], "edges": [[a, b,
["CZ"], {"fCZ": ...}], ...]}`, fidelities optional) or edge list (`a b [GATE ...]` per line).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common.errors import ConfigError

TWO_QUBIT_GATES = ("CZ", "XY")


FIDELITY_OF = {"CZ": "fCZ", "XY": "fXY"}  # the characteristic that rates each two-qubit gate


@dataclass
class Chip:
    name: str
    qubits: frozenset[int]
    gates: dict[tuple[int, int], frozenset[str]] = field(default_factory=dict)  # edge (a < b) -> {CZ, XY}
    qubit_info: dict[int, dict[str, float]] = field(default_factory=dict)  # characteristics per qubit
    edge_info: dict[tuple[int, int], dict[str, float]] = field(default_factory=dict)  # per edge (a < b)

    def __post_init__(self) -> None:
        self.gates = {(min(a, b), max(a, b)): frozenset(g) for (a, b), g in self.gates.items()
                      if a in self.qubits and b in self.qubits and a != b and g}
        self.qubit_info = {q: dict(v) for q, v in self.qubit_info.items() if q in self.qubits}
        self.edge_info = {(min(a, b), max(a, b)): dict(v) for (a, b), v in self.edge_info.items()
                          if (min(a, b), max(a, b)) in self.gates}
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

    @property
    def calibrated(self) -> bool:
        """Whether the chip carries any fidelity (an ISA or a user file with them)."""
        return bool(self.qubit_info) or bool(self.edge_info)

    def qubit_fidelity(self, q: int, name: str) -> float | None:
        """A qubit's characteristic (`fRO`, `fAR`, `fRB`, `fRB_simultaneous`), or None."""
        return self.qubit_info.get(q, {}).get(name)

    def gate_fidelity(self, a: int, b: int, gate: str) -> float | None:
        """The fidelity of two-qubit `gate` (CZ or XY) on edge (a, b), or None."""
        return self.edge_info.get((min(a, b), max(a, b)), {}).get(FIDELITY_OF[gate])

    def describe(self) -> str:
        both = sum(1 for g in self.gates.values() if len(g) == 2)
        text = (f"{self.name}: {len(self.qubits)} usable qubits, {len(self.gates)} edges "
                f"({both} with CZ and XY, {sum(1 for g in self.gates.values() if g == {'CZ'})} CZ only, "
                f"{sum(1 for g in self.gates.values() if g == {'XY'})} XY only)")
        if self.calibrated:
            def mean(vals: list[float]) -> str:
                return f"{sum(vals) / len(vals):.4f}" if vals else "-"
            fro = [v["fRO"] for v in self.qubit_info.values() if "fRO" in v]
            fcz = [v["fCZ"] for v in self.edge_info.values() if "fCZ" in v]
            fxy = [v["fXY"] for v in self.edge_info.values() if "fXY" in v]
            text += f"; mean fRO {mean(fro)}, fCZ {mean(fcz)} ({len(fcz)} edges), fXY {mean(fxy)} ({len(fxy)} edges)"
        return text


def _isa_characteristics(isa: Any) -> tuple[dict[str, set[tuple[int, ...]]], dict[int, dict[str, float]],
                                             dict[tuple[int, int], dict[str, float]]]:
    """(sites per operation, characteristics per qubit, per edge) of a parsed ISA."""
    sites: dict[str, set[tuple[int, ...]]] = {}
    qubit_info: dict[int, dict[str, float]] = {}
    edge_info: dict[tuple[int, int], dict[str, float]] = {}

    def keep(ids: tuple[int, ...], key: str, value: float | None, error: float | None) -> None:
        if value is None:
            return
        where = qubit_info.setdefault(ids[0], {}) if len(ids) == 1 else \
            edge_info.setdefault((min(ids), max(ids)), {})
        where[key] = float(value)
        if error is not None:
            where[f"{key}_error"] = float(error)

    for op in isa.instructions:
        for site in op.sites:
            ids = tuple(int(x) for x in site.node_ids)
            sites.setdefault(str(op.name).upper(), set()).add(ids)
            for c in site.characteristics if len(ids) in (1, 2) else ():
                keep(ids, c.name, c.value, c.error)
    for bench in isa.benchmarks:
        for site in bench.sites:
            ids = tuple(int(x) for x in site.node_ids)
            chars = list(site.characteristics)
            if len(ids) > 1 and len(chars) == len(ids):  # one value per qubit, benchmarked together
                for q, c in zip(ids, chars):
                    keep((q,), f"{c.name}_simultaneous", c.value, c.error)
            for c in chars if len(ids) == 1 else ():
                keep(ids, c.name, c.value, c.error)
    return sites, qubit_info, edge_info


def from_isa(path: str | Path) -> Chip:
    """A chip from a QCS ISA JSON (`architecture`, `instructions` and `benchmarks` with sites),
    its characteristics included (module doc)."""
    from qcs_sdk.qpu.isa import InstructionSetArchitecture

    path = Path(path)
    try:
        text = path.read_text()
        isa = InstructionSetArchitecture.from_raw(text)
        name = str(json.loads(text).get("name", path.stem))
    except OSError as exc:
        raise ConfigError(f"{path}: {exc.strerror}") from None
    except Exception as exc:  # qcs-sdk's parse errors (SerializeISAError) and bad JSON
        raise ConfigError(f"{path}: not a QCS ISA file ({type(exc).__name__}: {exc})") from None
    nodes = {int(n.node_id) for n in isa.architecture.nodes}
    sites, qubit_info, edge_info = _isa_characteristics(isa)

    def one(op: str) -> set[int]:
        return {s[0] for s in sites.get(op, set()) if len(s) == 1}

    usable = nodes & one("RX") & one("RZ") & one("MEASURE")
    gates: dict[tuple[int, int], set[str]] = {}
    for g in TWO_QUBIT_GATES:
        for s in sites.get(g, set()):
            if len(s) == 2:
                gates.setdefault((min(s), max(s)), set()).add(g)
    return Chip(name, frozenset(usable), {k: frozenset(v) for k, v in gates.items()}, qubit_info, edge_info)


def _fidelities(raw: object, where: str) -> dict[str, float]:
    """A user file's characteristics: names starting with f, values in (0, 1]."""
    if not isinstance(raw, dict):
        raise ValueError(f"{where}: fidelities must be an object like {{\"fCZ\": 0.97}}")
    out = {}
    for k, v in raw.items():
        if k == "id":
            continue
        val = float(v)
        if not (isinstance(k, str) and k.startswith("f") and 0.0 < val <= 1.0):
            raise ValueError(f"{where}: {k} = {v} (a fidelity fXX in (0, 1])")
        out[k] = val
    return out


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


def _user_json(data: dict[str, Any]) -> tuple[set[int], dict[tuple[int, int], frozenset[str]],
                                              dict[int, dict[str, float]], dict[tuple[int, int], dict[str, float]]]:
    edges: dict[tuple[int, int], frozenset[str]] = {}
    qubits: set[int] = set()
    qubit_info: dict[int, dict[str, float]] = {}
    edge_info: dict[tuple[int, int], dict[str, float]] = {}
    for e in data["edges"]:
        a, b = int(e[0]), int(e[1])
        edges[(a, b)] = frozenset(str(x).upper() for x in (e[2] if len(e) > 2 else ["CZ"]))
        if len(e) > 3:
            edge_info[(min(a, b), max(a, b))] = _fidelities(e[3], f"edge {a}-{b}")
    for q in data.get("qubits", [q for e in edges for q in e]):
        if isinstance(q, dict):
            qubits.add(int(q["id"]))
            qubit_info[int(q["id"])] = _fidelities(q, f"qubit {q['id']}")
        else:
            qubits.add(int(q))
    return qubits, edges, qubit_info, edge_info


def _edge_list(text: str) -> tuple[set[int], dict[tuple[int, int], frozenset[str]]]:
    edges: dict[tuple[int, int], frozenset[str]] = {}
    qubits: set[int] = set()
    for k, raw in enumerate(text.splitlines(), 1):
        ln = raw.split("#")[0].split()
        if not ln:
            continue
        if len(ln) < 2:
            raise ValueError(f"line {k}: expected 'a b [GATE ...]'")
        a, b = int(ln[0]), int(ln[1])
        edges[(a, b)] = frozenset(x.upper() for x in ln[2:]) or frozenset({"CZ"})
        qubits |= {a, b}
    return qubits, edges


def from_user(path: str | Path) -> Chip:
    """A user's chip: JSON {"qubits": [...], "edges": [[a, b] or [a, b, [gates]]]} or an edge list."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: {exc.strerror}") from None
    try:
        if text.lstrip().startswith("{"):
            data = json.loads(text)
            if "architecture" in data:
                return from_isa(path)
            qubits, edges, qubit_info, edge_info = _user_json(data)
        else:
            qubits, edges = _edge_list(text)
            qubit_info, edge_info = {}, {}
    except (ValueError, KeyError, TypeError, IndexError) as exc:
        raise ConfigError(f"{path}: bad chip description ({exc})") from None
    bad = {g for gs in edges.values() for g in gs} - set(TWO_QUBIT_GATES)
    if bad:
        raise ConfigError(f"{path}: unknown two-qubit gates {sorted(bad)} (CZ or XY)")
    for a, b in edge_info:
        for g in ("CZ", "XY"):
            if FIDELITY_OF[g] in edge_info[(a, b)] and g not in edges.get((a, b), edges.get((b, a), frozenset())):
                raise ConfigError(f"{path}: edge {a}-{b} rates {FIDELITY_OF[g]} but does not offer {g}")
    return Chip(path.stem, frozenset(qubits), edges, qubit_info, edge_info)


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
