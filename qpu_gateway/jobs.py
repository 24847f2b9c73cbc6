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
    state_program,
)
from common.quantum.statevector import LINE6_OBSERVABLES
from common.wire.messages import QpuJob
from common.wire.protocol import LAYOUT_WIDTH

PAIR_COLUMNS = {"4q": ((0, 2), (1, 3)),
                "line6": tuple((a - 1, b - 1) for a, b in LINE6_OBSERVABLES)}
WIDTH = LAYOUT_WIDTH


@dataclass(frozen=True)
class Task:
    """One circuit of one job: kind `pair` (head, query i, key j) or `key` / `query` (head, node)."""

    job: int
    kind: str
    head: int
    a: int
    b: int
    setting: str | tuple[str, str]
    program: Program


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
    keys, queries = job.keys.numpy(), job.queries.numpy()
    heads, n, _ = keys.shape
    tasks: list[Task] = []
    if job.layout == "factorized":
        st = factorized_settings(job.orientation)
        for h, node in itertools.product(range(heads), range(n)):
            for role, angles in (("key", keys[h, node]), ("query", queries[h, node])):
                for s in st[role]:
                    tasks.append(Task(index, role, h, node, -1, s, state_program(angles, s)))
        return tasks
    build = pair_program_4q if job.layout == "4q" else pair_program_line6
    for h, i, j in itertools.product(range(heads), range(n), range(n)):
        for basis in active_bases(job.layout, job.orientation):
            tasks.append(Task(index, "pair", h, i, j, basis, build(keys[h, j], queries[h, i], job.orientation, basis)))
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
        feats = {}
        for (role, h, node), ds in grouped.items():
            feats[(role, h, node)] = estimate_features(ds, ks if role == "key" else qs)
        for h, i, j in itertools.product(range(heads), range(n), range(n)):
            fk, sk = feats[("key", h, j)]
            fq, sq = feats[("query", h, i)]
            e, se = combine_features(fk, sk, fq, sq, job.orientation)
            values[h, i, j], var[h, i, j] = e, se**2
    else:
        cols = PAIR_COLUMNS[job.layout]
        for t, d in zip(tasks, dists):
            for k, c in enumerate(cols):
                mean, err = d.parity_mean(list(c))  # both qubits carry the same basis sign: the product's is +1
                values[t.head, t.a, t.b, k] += mean / 4
                var[t.head, t.a, t.b, k] += (err / 4) ** 2
    return torch.from_numpy(values), torch.from_numpy(np.sqrt(var))


def exact_values(job: QpuJob) -> torch.Tensor:
    """The closed form: pair_expectations(keys[h, j], queries[h, i]) -> [H, n, n, 2]."""
    k = job.keys[:, None, :, :]  # [H, 1, n(j), 3]
    q = job.queries[:, :, None, :]  # [H, n(i), 1, 3]
    k, q = torch.broadcast_tensors(k, q)
    return pair_expectations(k, q, job.orientation)
