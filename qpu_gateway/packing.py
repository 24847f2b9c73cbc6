"""Place as many vertex-disjoint copies of a circuit layout on a chip as possible.

Layouts and the subgraph each copy needs (logical positions in order):
- `line6`: a simple path of 6 qubits (positions 1..6 along the path);
- `4q`: a 4-cycle 1-2-3-4-1 (state preparation on 1-2 and 3-4, CNOTs on 1-4 and 2-3 for every
  orientation);
- `factorized`: an edge (a 2-qubit key or query state circuit).

Maximising the number of disjoint copies is maximum set packing. `pack` enumerates every
placement, starts from a greedy packing and improves it by branch and bound over "the first
uncovered qubit is left idle, or covered by one of its placements", pruning with the bound
`found + free coverable qubits // size`. Within `node_budget` it proves optimality (`optimal`);
beyond, it returns the best packing found. Utilisation is reported against the upper bound
`usable qubits // size`; `optimal` says whether the count is proven maximal.
"""

from __future__ import annotations

from dataclasses import dataclass

from common.errors import ConfigError
from common.wire.protocol import LAYOUT_WIDTH
from qpu_gateway.topology import Chip

SIZES = LAYOUT_WIDTH  # qubits per placement


def placements(chip: Chip, layout: str) -> list[tuple[int, ...]]:
    """Every placement of `layout` on `chip`, each once (a path and its reverse are one placement)."""
    if layout not in SIZES:
        raise ConfigError(f"unknown layout {layout!r} (line6, 4q or factorized)")
    if layout == "factorized":
        return [tuple(e) for e in chip.edges]
    return _lines(chip, 6) if layout == "line6" else _four_cycles(chip)


def _lines(chip: Chip, length: int) -> list[tuple[int, ...]]:
    """Simple paths of `length` qubits, each once (canonical: the smaller of a path and its reverse)."""
    out: set[tuple[int, ...]] = set()

    def extend(path: list[int]) -> None:
        if len(path) == length:
            t = tuple(path)
            out.add(min(t, t[::-1]))
            return
        for n in sorted(chip.neighbours(path[-1])):
            if n not in path:
                path.append(n)
                extend(path)
                path.pop()

    for q in sorted(chip.qubits):
        extend([q])
    return sorted(out)


def _four_cycles(chip: Chip) -> list[tuple[int, ...]]:
    """4-cycles a-b-c-d-a, canonical: a smallest, b < d."""
    out: set[tuple[int, ...]] = set()
    for a in sorted(chip.qubits):
        for b in chip.neighbours(a):
            for c in chip.neighbours(b) - {a}:
                for d in chip.neighbours(c) & chip.neighbours(a):
                    if len({a, b, c, d}) == 4 and a == min(a, b, c, d) and b < d:
                        out.add((a, b, c, d))
    return sorted(out)


@dataclass
class Packing:
    layout: str
    chip: str
    placements: list[tuple[int, ...]]
    usable_qubits: int
    candidates: int
    optimal: bool
    upper_bound: int
    nodes: int

    @property
    def count(self) -> int:
        return len(self.placements)

    @property
    def qubits_used(self) -> int:
        return self.count * SIZES[self.layout]

    @property
    def utilisation(self) -> float:
        """Placements found / the upper bound on disjoint placements."""
        return self.count / self.upper_bound if self.upper_bound else 1.0

    def describe(self) -> str:
        return (f"{self.layout} on {self.chip}: {self.count} disjoint placements "
                f"({self.qubits_used}/{self.usable_qubits} qubits), upper bound {self.upper_bound}"
                f"{' (optimal)' if self.optimal else ''}, {self.candidates} candidate placements")


class _Search:
    """Branch and bound for the most disjoint placements: branch on the lowest uncovered qubit
    (take one of its placements, or leave it idle), bound by the coverable qubits left / size."""

    def __init__(self, masks: list[int], by_qubit: dict[int, list[int]], size: int, start: list[int],
                 node_budget: int) -> None:
        self.masks, self.by_qubit, self.size, self.node_budget = masks, by_qubit, size, node_budget
        self.coverable = 0
        for m in masks:
            self.coverable |= m
        self.best = list(start)
        self.nodes = 0
        self.exhausted = False

    def run(self, used: int = 0, idle: int = 0, chosen: list[int] | None = None) -> None:
        chosen = [] if chosen is None else chosen
        self.nodes += 1
        if self.nodes > self.node_budget:
            self.exhausted = True
            return
        rest = self.coverable & ~used & ~idle
        if len(chosen) + bin(rest).count("1") // self.size <= len(self.best):
            return
        if not rest:
            self.best = list(chosen)  # the bound above guarantees it beats the best so far
            return
        v = (rest & -rest).bit_length() - 1
        for k in self.by_qubit[v]:
            if not self.masks[k] & (used | idle):
                chosen.append(k)
                self.run(used | self.masks[k], idle, chosen)
                chosen.pop()
                if self.exhausted:
                    return
        self.run(used, idle | (1 << v), chosen)


def _greedy(cands: list[tuple[int, ...]], masks: list[int], by_qubit: dict[int, list[int]],
            index: dict[int, int]) -> list[int]:
    """A first packing: placements touching low-degree qubits first."""
    deg = {i: len(v) for i, v in by_qubit.items()}
    order = sorted(range(len(cands)), key=lambda k: sum(deg[index[q]] for q in cands[k]))
    used, chosen = 0, []
    for k in order:
        if not masks[k] & used:
            used |= masks[k]
            chosen.append(k)
    return chosen


def pack(chip: Chip, layout: str, node_budget: int = 200_000) -> Packing:
    size = SIZES.get(layout)
    if size is None:
        raise ConfigError(f"unknown layout {layout!r} (line6, 4q or factorized)")
    cands = placements(chip, layout)
    index = {q: i for i, q in enumerate(sorted(chip.qubits))}
    masks = [sum(1 << index[q] for q in p) for p in cands]
    by_qubit: dict[int, list[int]] = {i: [] for i in index.values()}
    for k, cand in enumerate(cands):
        for q in cand:
            by_qubit[index[q]].append(k)
    search = _Search(masks, by_qubit, size, _greedy(cands, masks, by_qubit, index), node_budget)
    if cands:
        search.run()
    return Packing(layout, chip.name, [cands[k] for k in search.best], len(chip.qubits), len(cands),
                   not search.exhausted, len(chip.qubits) // size, search.nodes)
