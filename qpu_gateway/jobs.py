"""From a layer's key/query angles to circuits, and from measured distributions back to values.

A job's circuits ("tasks"): for the pair layouts (`4q`, `line6`) one circuit per head, query i,
key j and measurement setting (every qubit in X, Y or Z; settings whose terms vanish
identically for the layout and orientation are skipped, found numerically once); for
`factorized` one 2-qubit circuit per head, node, role (key or query state) and two-qubit setting
(`common.quantum.circuits.factorized_settings`). Estimates carry standard errors from the shot
counts (0 when a distribution is exact).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import cache

import numpy as np
import torch
from pyquil import Program

from common.quantum.analytic import feature_support, pair_expectations
from common.quantum.circuits import (
    BASES,
    Distribution,
    combine_features,
    estimate_features,
    exact_distribution,
    factorized_settings,
    pair_program_4q,
    pair_program_line6,
    program_from,
    template,
)
from common.quantum.statevector import LINE6_OBSERVABLES
from common.wire.messages import QpuJob
from common.wire.protocol import LAYOUT_WIDTH

PAIR_COLUMNS = {"4q": ((0, 2), (1, 3)),
                "line6": tuple((a - 1, b - 1) for a, b in LINE6_OBSERVABLES)}
WIDTH = LAYOUT_WIDTH


@dataclass(frozen=True)
class Task:
    """One circuit of one job: kind `pair` (head, query i, key j) or `key` / `query` (head, node).

    `angles`: [6] (the key's t1, t2, a, then the query's) for a pair, [3] (the state's) for a key
    or query state. The pyquil program is built only when a backend runs programs (`program`);
    the simulating backends read the template and the angles."""

    job: int
    kind: str
    head: int
    a: int
    b: int
    setting: str | tuple[str, str]
    layout: str
    orientation: str
    angles: np.ndarray

    @property
    def template(self) -> tuple[str, str, str | tuple[str, str]]:
        """(template layout, orientation, setting): what `circuits.template` takes."""
        return ("state" if self.kind != "pair" else self.layout), self.orientation, self.setting

    def angle_map(self) -> dict[str, np.ndarray]:
        if self.kind == "pair":
            return {"key": self.angles[:3], "query": self.angles[3:]}
        return {"state": self.angles}

    @property
    def program(self) -> Program:
        return program_from(template(*self.template), self.angle_map())


@cache
def active_bases(layout: str, orientation: str) -> tuple[str, ...]:
    """The X/Y/Z settings of a pair layout whose parity terms do not vanish identically
    (checked on 16 random angle sets with pyquil's wavefunction simulator)."""
    rng = np.random.default_rng(12345)
    build = pair_program_4q if layout == "4q" else pair_program_line6
    out = []
    for basis in BASES:
        biggest = 0.0
        for _ in range(16):
            key, query = rng.uniform(-np.pi, np.pi, 3), rng.uniform(-np.pi, np.pi, 3)
            d = exact_distribution(build(key, query, orientation, basis), WIDTH[layout])
            biggest = max(biggest, *(abs(d.parity_mean(list(c))[0]) for c in PAIR_COLUMNS[layout]))
        if biggest > 1e-9:
            out.append(basis)
    return tuple(out)


def settings_per_circuit(layout: str, orientation: str) -> dict[str, int]:
    if layout == "factorized":
        s = factorized_settings(orientation)
        return {"key": len(s["key"]), "query": len(s["query"])}
    return {"pair": len(active_bases(layout, orientation))}


def circuit_count(job: QpuJob) -> int:
    """How many circuits `expand` makes of `job` (without building them): the gateway's budget."""
    heads, n, _ = job.keys.shape
    per_circuit = settings_per_circuit(job.layout, job.orientation)
    if job.layout == "factorized":  # one state circuit per node, role and setting
        return heads * n * (per_circuit["key"] + per_circuit["query"])
    return heads * n * n * per_circuit["pair"]


def expand(index: int, job: QpuJob) -> list[Task]:
    keys, queries = job.keys.double().numpy(), job.queries.double().numpy()
    heads, n, _ = keys.shape
    lay, o = job.layout, job.orientation
    tasks: list[Task] = []
    if lay == "factorized":
        st = factorized_settings(o)
        for h, node in itertools.product(range(heads), range(n)):
            for role, angles in (("key", keys[h, node]), ("query", queries[h, node])):
                for s in st[role]:
                    tasks.append(Task(index, role, h, node, -1, s, lay, o, angles))
        return tasks
    for h, i, j in itertools.product(range(heads), range(n), range(n)):
        pair = np.concatenate([keys[h, j], queries[h, i]])
        for basis in active_bases(lay, o):
            tasks.append(Task(index, "pair", h, i, j, basis, lay, o, pair))
    return tasks


def estimate(job: QpuJob, tasks: list[Task], dists: list[Distribution]) -> tuple[torch.Tensor, torch.Tensor]:
    """values, stderr [H, n, n, 2] from the job's tasks and their distributions (same order)."""
    heads, n, _ = job.keys.shape
    values = np.zeros((heads, n, n, 2))
    var = np.zeros((heads, n, n, 2))
    if job.layout == "factorized":
        ks, qs = feature_support(job.orientation)
        grouped: dict[tuple[str, int, int], dict] = {}
        for t, d in zip(tasks, dists):
            grouped.setdefault((t.kind, t.head, t.a), {})[t.setting] = d
        fk, sk = np.zeros((heads, n, 16)), np.zeros((heads, n, 16))
        fq, sq = np.zeros((heads, n, 16)), np.zeros((heads, n, 16))
        for (role, h, node), ds in grouped.items():
            f, s = estimate_features(ds, ks if role == "key" else qs)
            if role == "key":
                fk[h, node], sk[h, node] = f, s
            else:
                fq[h, node], sq[h, node] = f, s
        # e[h, i, j] from key j's and query i's features, all pairs at once
        e, se = combine_features(fk[:, None, :, :], sk[:, None, :, :], fq[:, :, None, :], sq[:, :, None, :],
                                 job.orientation)
        values, var = e, se**2
    else:
        cols = PAIR_COLUMNS[job.layout]
        for t, d in zip(tasks, dists):
            mean, err = d.parity_means(cols)  # both qubits carry the same basis sign: the product's is +1
            values[t.head, t.a, t.b] += mean / 4
            var[t.head, t.a, t.b] += (err / 4) ** 2
    return torch.from_numpy(values), torch.from_numpy(np.sqrt(var))


def exact_values(job: QpuJob) -> torch.Tensor:
    """The closed form: pair_expectations(keys[h, j], queries[h, i]) -> [H, n, n, 2]."""
    k = job.keys[:, None, :, :]  # [H, 1, n(j), 3]
    q = job.queries[:, :, None, :]  # [H, n(i), 1, 3]
    k, q = torch.broadcast_tensors(k, q)
    return pair_expectations(k, q, job.orientation)
