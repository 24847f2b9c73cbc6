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

Objectives (`pack(..., objective=...)`), from a calibrated chip's estimated success probability
of each placement (qpu_gateway/fidelity.py `placement_score`):
- `count`: the most placements (the above);
- `fidelity`: the most placements, then the largest product of their scores;
- `threshold`: only placements scoring at least `threshold`, then as `fidelity`;
and `count=K`: exactly K placements with the largest product (a call that needs K < the maximum
uses the best K). The scored search is the same branch and bound on (count, sum of log scores)
lexicographically, placements tried best first, pruned also by `found + needed * best log score
left`; placements come sorted by score, best first.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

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
    objective: str = "count"
    scores: list[float] = field(default_factory=list)  # each placement's estimated success probability

    @property
    def score(self) -> float:
        """The product of the placements' scores (1.0 when none)."""
        return math.prod(self.scores) if self.scores else 1.0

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
        text = (f"{self.layout} on {self.chip}: {self.count} disjoint placements "
                f"({self.qubits_used}/{self.usable_qubits} qubits), upper bound {self.upper_bound}"
                f"{' (optimal)' if self.optimal else ''}, {self.candidates} candidate placements")
        if self.scores and any(s < 1.0 for s in self.scores):
            text += (f"; objective {self.objective}, scores {min(self.scores):.3f}..{max(self.scores):.3f}, "
                     f"product {self.score:.3g}")
        return text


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


def _size(layout: str) -> int:
    size = SIZES.get(layout)
    if size is None:
        raise ConfigError(f"unknown layout {layout!r} (line6, 4q or factorized)")
    return size


def _bitsets(chip: Chip, cands: list[tuple[int, ...]]) -> tuple[dict[int, int], list[int], dict[int, list[int]]]:
    """(bit of each qubit, each candidate's qubits as a bit mask, the candidates on each bit)."""
    index = {q: i for i, q in enumerate(sorted(chip.qubits))}
    masks = [sum(1 << index[q] for q in p) for p in cands]
    by_qubit: dict[int, list[int]] = {i: [] for i in index.values()}
    for k, cand in enumerate(cands):
        for q in cand:
            by_qubit[index[q]].append(k)
    return index, masks, by_qubit


def pack(chip: Chip, layout: str, node_budget: int = 200_000) -> Packing:
    size = _size(layout)
    cands = placements(chip, layout)
    index, masks, by_qubit = _bitsets(chip, cands)
    search = _Search(masks, by_qubit, size, _greedy(cands, masks, by_qubit, index), node_budget)
    if cands:
        search.run()
    return Packing(layout, chip.name, [cands[k] for k in search.best], len(chip.qubits), len(cands),
                   not search.exhausted, len(chip.qubits) // size, search.nodes)


class _ScoredSearch:
    """Branch and bound for (most placements, largest sum of log scores), or with `target` exactly
    that many placements and the largest sum of log scores."""

    def __init__(self, masks: list[int], logs: list[float], by_qubit: dict[int, list[int]], size: int,
                 target: int | None, node_budget: int) -> None:
        self.masks, self.logs, self.size, self.target, self.node_budget = masks, logs, size, target, node_budget
        self.by_qubit = {q: sorted(ks, key=lambda k: -logs[k]) for q, ks in by_qubit.items()}
        self.order = sorted(range(len(masks)), key=lambda k: -logs[k])
        self.coverable = 0
        for m in masks:
            self.coverable |= m
        self.best: list[int] = []
        self.best_key = (-1, -math.inf)
        self.nodes = 0
        self.exhausted = False
        self._greedy()

    def _greedy(self) -> None:
        used, chosen = 0, list[int]()
        for k in self.order:
            if not self.masks[k] & used and (self.target is None or len(chosen) < self.target):
                used |= self.masks[k]
                chosen.append(k)
        if self.target is None or len(chosen) == self.target:
            self.best, self.best_key = chosen, (len(chosen), sum(self.logs[k] for k in chosen))

    def _best_log_left(self, free: int) -> float:
        for k in self.order:  # best first: the first candidate inside the free qubits bounds them all
            if not self.masks[k] & ~free:
                return self.logs[k]
        return -math.inf

    def _done(self, rest: int, chosen: list[int], logsum: float) -> bool:
        """Record `chosen` if it is a better solution; whether this node needs no branching."""
        more = bin(rest).count("1") // self.size
        if self.target is not None:
            if len(chosen) == self.target:
                if logsum > self.best_key[1]:
                    self.best, self.best_key = list(chosen), (len(chosen), logsum)
                return True
            need = self.target - len(chosen)
            return more < need or logsum + need * self._best_log_left(rest) <= self.best_key[1]
        top = len(chosen) + more
        need = self.best_key[0] - len(chosen)
        if top < self.best_key[0] or (top == self.best_key[0] and need > 0
                                       and logsum + need * self._best_log_left(rest) <= self.best_key[1]):
            return True
        if not rest and (len(chosen), logsum) > self.best_key:
            self.best, self.best_key = list(chosen), (len(chosen), logsum)
        return not rest

    def run(self, used: int = 0, idle: int = 0, chosen: list[int] | None = None, logsum: float = 0.0) -> None:
        chosen = [] if chosen is None else chosen
        self.nodes += 1
        if self.nodes > self.node_budget:
            self.exhausted = True
            return
        rest = self.coverable & ~used & ~idle
        if self._done(rest, chosen, logsum):
            return
        if not rest:
            return
        v = (rest & -rest).bit_length() - 1
        for k in self.by_qubit[v]:
            if not self.masks[k] & (used | idle):
                chosen.append(k)
                self.run(used | self.masks[k], idle, chosen, logsum + self.logs[k])
                chosen.pop()
                if self.exhausted:
                    return
        self.run(used, idle | (1 << v), chosen, logsum)


OBJECTIVES = ("count", "fidelity", "threshold")


def pack_scored(chip: Chip, layout: str, objective: str = "fidelity", threshold: float = 0.0,
                count: int | None = None, node_budget: int = 200_000) -> Packing:
    """`pack` by an objective of the placements' scores (module doc); `count`: exactly that many."""
    from qpu_gateway.fidelity import placement_score

    if objective not in OBJECTIVES:
        raise ConfigError(f"unknown packing objective {objective!r} (count, fidelity or threshold)")
    size = _size(layout)
    if count is not None and count < 1:
        raise ConfigError(f"--count must be >= 1, got {count}")
    if objective == "count" and count is None:
        pk = pack(chip, layout, node_budget)
        pk.scores = [placement_score(chip, layout, p) for p in pk.placements]
        return pk
    every = placements(chip, layout)
    scores = {p: placement_score(chip, layout, p) for p in every}
    cands = [p for p in every if objective != "threshold" or scores[p] >= threshold]
    _, masks, by_qubit = _bitsets(chip, cands)
    logs = [math.log(scores[p]) if scores[p] > 0 else -1e9 for p in cands]
    search = _ScoredSearch(masks, logs, by_qubit, size, count, node_budget)
    if cands:
        search.run()
    chosen = sorted((cands[k] for k in search.best), key=lambda p: -scores[p])
    if count is not None and len(chosen) < count:
        above = f" scoring >= {threshold}" if objective == "threshold" else ""
        raise ConfigError(f"{chip.name} cannot hold {count} disjoint {layout} placements{above}"
                          + (" (search budget exhausted)" if search.exhausted else ""))
    return Packing(layout, chip.name, chosen, len(chip.qubits), len(cands), not search.exhausted,
                   len(chip.qubits) // size, search.nodes, objective if count is None else f"{objective}, {count}",
                   [scores[p] for p in chosen])
