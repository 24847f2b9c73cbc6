"""Running a batch of gateway jobs on the chip: packing, calls, readout mitigation, estimates.

The circuits of every job of one layout are packed into shared calls (the packing's disjoint
placements x `rounds` rounds separated by an active RESET); deadlines are checked before every
call, so a job whose deadline passes while its batch runs is dropped from the later calls; a
simulating backend runs a batch in chunks of at most CHUNK_CIRCUITS circuits with the deadlines
checked between them (its memory bounded by a chunk). Each job gets its values, standard errors
and the statistics of the calls that served it. No transport and no queue here (qpu_gateway/core.py).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from common.errors import ConfigError
from common.quantum.circuits import Distribution
from qpu_gateway.backends import Backend, Call, build_call
from qpu_gateway.jobs import Task, estimate, exact_values, expand, settings_per_circuit
from qpu_gateway.packing import Packing, pack, pack_scored
from qpu_gateway.topology import Chip

log = logging.getLogger(__name__)

CHUNK_CIRCUITS = 8192  # circuits a simulating backend runs at once (~25 MB), deadlines checked between chunks


class ReadoutCorrection:
    """Per-qubit symmetric flip rates eps_q: parity means are divided by prod(1 - 2 eps_q)."""

    def __init__(self, eps: dict[int, float]) -> None:
        self.eps = eps

    def apply(self, d: Distribution, placement: tuple[int, ...]) -> Distribution:
        scale = np.array([1 - 2 * self.eps.get(q, 0.0) for q in placement])
        return _Mitigated(d.bits, d.weights, d.shots, scale)


class _Mitigated(Distribution):
    def __init__(self, bits: np.ndarray, weights: np.ndarray, shots: int | None, scale: np.ndarray) -> None:
        super().__init__(bits, weights, shots)
        self.scale = scale

    def parity_means(self, col_sets: tuple[tuple[int, ...], ...]) -> tuple[np.ndarray, np.ndarray]:
        m, se = super().parity_means(col_sets)
        f = np.array([float(np.prod(self.scale[list(c)])) if c else 1.0 for c in col_sets])
        return m / f, se / f


@dataclass
class Answer:
    """One job's result: values and standard errors [H, N, N, 2], the statistics of its calls."""

    pending: Any
    values: torch.Tensor
    stderr: torch.Tensor
    stats: dict[str, Any]


@dataclass
class Tally:
    """What a batch cost: calls, circuits, shots, slots filled and offered (each field the name of
    the `GatewayCounters` field it adds to: qpu_gateway/core.py)."""

    calls: int = 0
    circuits: int = 0
    shots: int = 0
    slots_used: int = 0
    slots_offered: int = 0


class Executor:
    """The chip, its backend, the packings of each layout and what each placement has run."""

    def __init__(self, chip: Chip, backend: Backend, rounds: int = 1, correction: ReadoutCorrection | None = None,
                 objective: str = "count", threshold: float = 0.0) -> None:
        self.chip = chip
        self.backend = backend
        self.rounds = max(1, rounds)
        self.correction = correction
        self.objective = objective  # packing by count, fidelity or threshold (qpu_gateway/packing.py)
        self.threshold = threshold
        self.packings: dict[str, Packing] = {}
        self._best: dict[tuple[str, int], list[tuple[int, ...]]] = {}  # the best k placements per layout
        self.placement_circuits: dict[str, dict[tuple[int, ...], int]] = {}  # circuits run per placement

    def packing(self, layout: str) -> Packing:
        if layout not in self.packings:
            if self.objective == "count":
                self.packings[layout] = pack(self.chip, layout)
            else:
                self.packings[layout] = pack_scored(self.chip, layout, self.objective, self.threshold)
            if not self.packings[layout].count:
                log.warning("no %s placement on %s%s", layout, self.chip.name,
                            " above the threshold" if self.objective == "threshold" else "")
            log.info("%s", self.packings[layout].describe())
        return self.packings[layout]

    def placements_for(self, layout: str, k: int) -> list[tuple[int, ...]]:
        """The placements of a call of `k` circuits: the packing's; when k is less than its count
        and the packing goes by fidelity, the best k disjoint placements (exact, cached per k)."""
        pk = self.packing(layout)
        if self.objective == "count" or k >= pk.count or not self.chip.calibrated:
            return pk.placements
        if (layout, k) not in self._best:
            try:
                best = pack_scored(self.chip, layout, self.objective, self.threshold, count=k).placements
            except ConfigError as exc:  # the search's budget ran out before K: the packing's own serve
                log.warning("best %d %s placements not found (%s); using the packing's", k, layout, exc)
                best = pk.placements
            self._best[layout, k] = best
        return self._best[layout, k]

    def run(self, group: list[Any], expired: Callable[[Any, float], bool], now: Callable[[], float]
            ) -> tuple[list[Answer], Tally]:
        """Every live job of `group` (each with `.job`, `.reply`, `.received`: core.Pending) answered,
        by layout; `expired(p, t)` answers a job past its deadline and says so (checked before every call)."""
        answers: list[Answer] = []
        tally = Tally()
        if not self.backend.runs_circuits:
            for p in group:
                if expired(p, now()):
                    continue
                v = exact_values(p.job)
                stats = {"circuits": 0, "calls": 0, "shots": 0, "layout": p.job.layout,
                         "settings": settings_per_circuit(p.job.layout, p.job.orientation)}
                answers.append(Answer(p, v, torch.zeros_like(v), stats))
            return answers, tally
        by_layout: dict[str, list[Any]] = {}
        for p in group:
            by_layout.setdefault(p.job.layout, []).append(p)
        for layout, jobs in by_layout.items():
            answers += self._run_layout(layout, jobs, expired, now, tally)
        return answers, tally

    def _run_layout(self, layout: str, group: list[Any], expired: Callable[[Any, float], bool],
                    now: Callable[[], float], tally: Tally) -> list[Answer]:
        pk = self.packing(layout)
        tasks: list[Task] = []
        for idx, p in enumerate(group):
            tasks.extend(expand(idx, p.job))
        shots = max(p.job.shots for p in group)  # one call has one shot count; jobs get at least theirs
        per_call = pk.count * self.rounds
        done: list[tuple[Task, Distribution]] = []
        calls_of: dict[int, set[int]] = {i: set() for i in range(len(group))}
        n_calls = 0
        pos = 0
        simulated: list[tuple[Task, tuple[int, ...], int]] = []  # (task, placement, round): every call at once
        used = self.placement_circuits.setdefault(layout, {})
        while pos < len(tasks):
            chunk, pos = _next_call(group, tasks, pos, per_call, expired, now())
            if not chunk:
                continue
            plcs = self.placements_for(layout, len(chunk))
            turn = n_calls % len(plcs) if plcs else 0  # call c starts on placement c mod K, so that
            plcs = [*plcs[turn:], *plcs[:turn]]  # no kind of circuit (a key node, a setting) is pinned to one
            if self.backend.simulates:
                simulated += [(t, plcs[n % len(plcs)], n // len(plcs)) for n, t in enumerate(chunk)]
                if len(simulated) >= CHUNK_CIRCUITS:  # run what is gathered; deadlines checked before the next
                    done.extend(self._simulate(simulated, shots))
                    simulated = []
            else:
                call: Call = build_call(layout, [t.program for t in chunk], plcs, self.chip)
                out = self.backend.run(call, shots)
                done.extend(zip(chunk, self._mitigate(out, [s.placement for s in call.slots])))
            for t in chunk:
                calls_of[t.job].add(n_calls)
            n_calls += 1
            for n in range(len(chunk)):  # circuit n runs on the turned list's placement n mod K (round n div K)
                used[plcs[n % len(plcs)]] = used.get(plcs[n % len(plcs)], 0) + 1
            tally.calls += 1
            tally.circuits += len(chunk)
            tally.shots += shots
            tally.slots_used += len(chunk)
            tally.slots_offered += per_call
        if simulated:
            done.extend(self._simulate(simulated, shots))
        by_job: dict[int, tuple[list[Task], list[Distribution]]] = {i: ([], []) for i in range(len(group))}
        for t, d in done:
            by_job[t.job][0].append(t)
            by_job[t.job][1].append(d)
        answers = []
        for i, p in enumerate(group):
            if p.reply is not None:  # timed out while its batch ran
                continue
            ts, ds = by_job[i]
            v, se = estimate(p.job, ts, ds)
            shared = sum(1 for c in calls_of[i] if any(c in calls_of[o] for o in calls_of if o != i))
            stats = {"layout": layout, "circuits": len(ts), "calls": len(calls_of[i]), "shared_calls": shared,
                     "batch_jobs": len(group), "batch_calls": n_calls, "shots": shots,
                     "settings": settings_per_circuit(layout, p.job.orientation),
                     "placements_per_call": pk.count, "rounds": self.rounds,
                     "utilisation": len(tasks) / (n_calls * per_call) if n_calls else 0.0,
                     "chip": self.chip.name, "mitigated": self.correction is not None}
            answers.append(Answer(p, v, se, stats))
        return answers

    def _simulate(self, simulated: list[tuple[Task, tuple[int, ...], int]], shots: int
                  ) -> list[tuple[Task, Distribution]]:
        """One chunk of a simulating backend's circuits: (task, placement, round) each."""
        placed = [plc for _, plc, _ in simulated]
        out = self.backend.run_tasks([t for t, _, _ in simulated], placed, self.chip, shots,
                                     [r for _, _, r in simulated])
        return list(zip([t for t, _, _ in simulated], self._mitigate(out, placed)))

    def _mitigate(self, dists: list[Distribution], placements: list[tuple[int, ...]]) -> list[Distribution]:
        if self.correction is None:
            return dists
        return [self.correction.apply(d, plc) for d, plc in zip(dists, placements)]


def _next_call(group: list[Any], tasks: list[Task], pos: int, per_call: int, expired: Callable[[Any, float], bool],
               now: float) -> tuple[list[Task], int]:
    """The next call's tasks from `pos` on (and the position after them): deadlines are checked
    first, and the tasks of expired jobs are left out of this and every later call."""
    dead = {i for i, p in enumerate(group) if expired(p, now)}
    chunk: list[Task] = []
    while pos < len(tasks) and len(chunk) < per_call:
        if tasks[pos].job not in dead:
            chunk.append(tasks[pos])
        pos += 1
    return chunk, pos
