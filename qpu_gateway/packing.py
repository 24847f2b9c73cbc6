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
    out: set[tuple[int, ...]] = set()
    qs = sorted(chip.qubits)
    if layout == "factorized":
        return chip.edges
    if layout == "line6":
        def extend(path: list[int]) -> None:
            if len(path) == 6:
                t = tuple(path)
                out.add(min(t, t[::-1]))
                return
            for n in sorted(chip.neighbours(path[-1])):
                if n not in path:
                    path.append(n)
                    extend(path)
                    path.pop()
        for q in qs:
            extend([q])
        return sorted(out)
    for a in qs:  # 4-cycles a-b-c-d-a, canonical: a smallest, b < d
        for b in chip.neighbours(a):
            for c in chip.neighbours(b):
                if c in (a,):
                    continue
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
    coverable = 0
    for m in masks:
        coverable |= m

    # greedy start: placements touching low-degree qubits first
    deg = {i: len(v) for i, v in by_qubit.items()}
    order = sorted(range(len(cands)), key=lambda k: sum(deg[index[q]] for q in cands[k]))
    used, greedy = 0, []
    for k in order:
        if not masks[k] & used:
            used |= masks[k]
            greedy.append(k)
    best = list(greedy)
    nodes = 0
    exhausted = False

    def free_coverable(used: int, idle: int) -> int:
        return bin(coverable & ~used & ~idle).count("1")

    def search(used: int, idle: int, chosen: list[int]) -> None:
        nonlocal best, nodes, exhausted
        nodes += 1
        if nodes > node_budget:
            exhausted = True
            return
        if len(chosen) + free_coverable(used, idle) // size <= len(best):
            return
        rest = coverable & ~used & ~idle
        if not rest:
            if len(chosen) > len(best):
                best = list(chosen)
            return
        v = (rest & -rest).bit_length() - 1
        for k in by_qubit[v]:
            if not masks[k] & (used | idle):
                chosen.append(k)
                search(used | masks[k], idle, chosen)
                chosen.pop()
                if exhausted:
                    return
        search(used, idle | (1 << v), chosen)

    if cands:
        search(0, 0, [])
    return Packing(layout, chip.name, [cands[k] for k in best], len(chip.qubits), len(cands), not exhausted,
                   len(chip.qubits) // size, nodes)
