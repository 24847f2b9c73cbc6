"""pyquil programs for the three hardware layouts, and estimators from bitstrings.

Layouts (docs/design.md, Conventions):
- `4q`: the pair circuit on four qubits (key on 1, 2; query on 3, 4); three measurement settings
  (every qubit in X, in Y, in Z), each giving one term of both <S1.S3> and <S2.S4>.
- `line6`: the paper's SWAP-free layout on a path of six qubits, positions (query copy A q1, q2,
  key q1, q2, query copy B q1, q2); CNOTs only between neighbours; measures S(3).S(5), S(4).S(2).
- `factorized`: one 2-qubit circuit per key state and per query state, measured in the Pauli bases
  that the factorisation needs (common.quantum.analytic): O(n) circuits per head instead of O(n^2).

Programs here use logical gates (RY, H, CNOT, RZ, RX); the gateway compiles them to a chip's native
gates. The entangler exp(-i a Z(x)X) = H2 CNOT12 RZ2(2a) CNOT12 H2.
Bit order: `bits[:, k]` is the k-th qubit of the program's qubit list.
"""

from __future__ import annotations

import functools
import itertools
import warnings
from dataclasses import dataclass
from functools import cache
from typing import Any

import numpy as np
from pyquil import Program
from pyquil.gates import CNOT, RX, RY, RZ, H
from pyquil.simulation import NumpyWavefunctionSimulator

from common.quantum.analytic import coupling_matrices, feature_support
from common.quantum.paulis import ORIENTATIONS, RX_HALF_PI_Y_SIGN
from common.quantum.statevector import LINE6_CNOTS, LINE6_OBSERVABLES

# pyquil 4.22 marks its NumPy simulators deprecated in favour of v5's; they are what v4 offers offline.
warnings.filterwarnings("ignore", message="Call to deprecated", module=r"pyquil\..*")
warnings.filterwarnings("ignore", message="Call to deprecated", module=__name__)

from common.wire.protocol import LAYOUT_WIDTH, LAYOUTS  # noqa: E402  (re-exported: the names live in one place)

BASES = "XYZ"


# A circuit template: its gates in time order as (name, qubits, parameter); the parameter is None
# (no angle), a float (a fixed angle) or (role, index, factor): factor * angles[role][index], where
# role is "key", "query" or "state". Templates are the one definition of the layouts' circuits: the
# pyquil programs (`program_from`) and the batched simulator (`batched_probabilities`) read them.
Param = float | tuple[str, int, float] | None
Op = tuple[str, tuple[int, ...], Param]


def _rotate_ops(q: int, basis: str) -> list[Op]:
    """The rotation after which a Z measurement on q measures `basis` (up to the Y sign)."""
    if basis == "X":
        return [("H", (q,), None)]
    if basis == "Y":
        return [("RX", (q,), float(np.pi / 2))]
    if basis in ("Z", "I"):
        return []
    raise ValueError(f"basis must be X, Y, Z or I, got {basis!r}")


def _sign(basis: str) -> float:
    return RX_HALF_PI_Y_SIGN if basis == "Y" else 1.0


def _state_ops(role: str, q1: int, q2: int) -> list[Op]:
    """exp(-i a Z_q1 X_q2) RY_q1(t1) RY_q2(t2) |00>, angles (t1, t2, a) of `role`."""
    return [("RY", (q1,), (role, 0, 1.0)), ("RY", (q2,), (role, 1, 1.0)), ("H", (q2,), None),
            ("CNOT", (q1, q2), None), ("RZ", (q2,), (role, 2, 2.0)), ("CNOT", (q1, q2), None), ("H", (q2,), None)]


@cache
def template(layout: str, orientation: str = "QK", setting: str | tuple[str, str] | None = None) -> tuple[Op, ...]:
    """The circuit of `layout` ("4q", "line6", or "state": one key or query state of `factorized`)
    on logical qubits 0..k-1, rotated for a measurement setting (a basis for the pair layouts, a
    two-qubit setting for a state; None: no rotation)."""
    ops: list[Op] = []
    if layout == "4q":
        ops += _state_ops("key", 0, 1) + _state_ops("query", 2, 3)
        ops += [("CNOT", (c - 1, t - 1), None) for c, t in ORIENTATIONS[orientation]]
        measured: tuple[int, ...] = (0, 1, 2, 3)
    elif layout == "line6":
        ops += _state_ops("query", 0, 1) + _state_ops("key", 2, 3) + _state_ops("query", 4, 5)
        ops += [("CNOT", (c - 1, t - 1), None) for c, t in LINE6_CNOTS[orientation]]
        measured = (1, 2, 3, 4)
    elif layout == "state":
        ops += _state_ops("state", 0, 1)
        if setting is not None:
            assert isinstance(setting, tuple)
            return tuple(ops + _rotate_ops(0, setting[0]) + _rotate_ops(1, setting[1]))
        return tuple(ops)
    else:
        raise ValueError(f"no template for layout {layout!r}")
    if setting is not None:
        assert isinstance(setting, str)
        for q in measured:
            ops += _rotate_ops(q, setting)
    return tuple(ops)


def template_width(layout: str) -> int:
    """Qubits of a template: a layout's width, 2 for one state of `factorized`."""
    return 2 if layout == "state" else LAYOUT_WIDTH[layout]


def _angle(param: Param, angles: dict[str, Any]) -> float:
    if isinstance(param, tuple):
        role, i, factor = param
        return factor * float(angles[role][i])
    assert param is not None
    return float(param)


_GATES = {"RX": RX, "RY": RY, "RZ": RZ}


def gate_list(ops: tuple[Op, ...], angles: dict[str, Any],
              qubits: tuple[int, ...] | None = None) -> list[tuple[str, list[int], list[float]]]:
    """A template's gates with these angles as (name, qubits, parameters), on `qubits` (default
    0..k-1): what `program_from` writes as pyquil gates, and what qpu_gateway/native.py
    `compile_template` compiles without building a program."""
    return [(name, [q if qubits is None else qubits[q] for q in qs],
             [] if name in ("H", "CNOT") else [_angle(param, angles)]) for name, qs, param in ops]


def program_from(ops: tuple[Op, ...], angles: dict[str, Any], qubits: tuple[int, ...] | None = None) -> Program:
    """The pyquil program of a template with these angles, on `qubits` (default 0..k-1)."""
    p = Program()
    for name, on, params in gate_list(ops, angles, qubits):
        if name == "H":
            p += H(on[0])
        elif name == "CNOT":
            p += CNOT(on[0], on[1])
        else:
            p += _GATES[name](params[0], on[0])
    return p


def pair_program_4q(key, query, orientation: str = "QK", basis: str | None = None,
                    qubits: tuple[int, int, int, int] = (0, 1, 2, 3)) -> Program:
    """The 4-qubit pair circuit on `qubits` (logical 1..4), optionally rotated for a setting."""
    return program_from(template("4q", orientation, basis), {"key": key, "query": query}, qubits)


def pair_program_line6(key, query, orientation: str = "QK", basis: str | None = None,
                       qubits: tuple[int, ...] = (0, 1, 2, 3, 4, 5)) -> Program:
    """The paper's 6-qubit line layout on `qubits` (positions 1..6)."""
    return program_from(template("line6", orientation, basis), {"key": key, "query": query}, qubits)


def state_program(angles, setting: tuple[str, str] | None = None, qubits: tuple[int, int] = (0, 1)) -> Program:
    """A key or query state alone (factorized layout), rotated for a two-qubit setting."""
    return program_from(template("state", "QK", setting), {"state": angles}, qubits)


# ----------------------------------------------------------------------------- batched simulation

_H_MAT = np.array([[1, 1], [1, -1]], dtype=complex) / np.sqrt(2)


def rotations(name: str, t: np.ndarray) -> np.ndarray:
    """[C, 2, 2] matrices of RX, RY or RZ at angles t [C] (here and in qpu_gateway/density.py)."""
    c, s = np.cos(t / 2), np.sin(t / 2)
    m = np.zeros((t.shape[0], 2, 2), dtype=complex)
    if name == "RX":
        m[:, 0, 0] = m[:, 1, 1] = c
        m[:, 0, 1] = m[:, 1, 0] = -1j * s
    elif name == "RY":
        m[:, 0, 0] = m[:, 1, 1] = c
        m[:, 0, 1], m[:, 1, 0] = -s, s
    else:
        m[:, 0, 0], m[:, 1, 1] = np.exp(-0.5j * t), np.exp(0.5j * t)
    return m


@cache
def _cnot_permutation(n: int, control: int, target: int) -> np.ndarray:
    idx = np.arange(2**n)
    cbit, tbit = 1 << (n - 1 - control), 1 << (n - 1 - target)
    return np.where(idx & cbit, idx ^ tbit, idx)


def batched_probabilities(ops: tuple[Op, ...], n: int, angles: dict[str, np.ndarray], initial: int = 0
                          ) -> np.ndarray:
    """Outcome probabilities [C, 2^n] of C circuits of one template at once (angles[role]: [C, 3]),
    started in basis state `initial` (0: all |0>); qubit 0 the most significant bit, as
    `wavefunction` and `Distribution.bits` order them."""
    count = next(iter(angles.values())).shape[0]
    psi = np.zeros((count, 2**n), dtype=complex)
    psi[:, initial] = 1.0
    for name, qs, param in ops:
        if name == "CNOT":
            psi = psi[:, _cnot_permutation(n, qs[0], qs[1])]
            continue
        q = qs[0]
        view = psi.reshape(count, 2**q, 2, 2 ** (n - q - 1))
        if name == "H":
            view = np.einsum("ij,cajb->caib", _H_MAT, view)
        else:
            if isinstance(param, tuple):
                role, i, factor = param
                t = factor * np.asarray(angles[role][:, i], dtype=float)
            else:
                t = np.full(count, float(param))  # type: ignore[arg-type]
            view = np.einsum("cij,cajb->caib", rotations(name, t), view)
        psi = view.reshape(count, 2**n)
    p = np.abs(psi) ** 2
    return p / p.sum(1, keepdims=True)


@cache
def factorized_settings(orientation: str = "QK") -> dict[str, tuple[tuple[str, str], ...]]:
    """Two-qubit measurement settings covering the key and the query features (greedy set cover).

    A setting (b1, b2) measures every Pauli P1 P2 with P1 in {I, b1}, P2 in {I, b2}.
    """
    ks, qs = feature_support(orientation)
    out = {}
    for role, feats in (("key", ks), ("query", qs)):
        need = {(("IXYZ"[f // 4]), ("IXYZ"[f % 4])) for f in feats if f != 0}
        chosen: list[tuple[str, str]] = []
        while need:
            best = max(itertools.product(BASES, BASES),
                       key=lambda s: (sum(covers(s, p) for p in need), s))
            chosen.append(best)
            need = {p for p in need if not covers(best, p)}
        out[role] = tuple(sorted(chosen))
    return out


def covers(setting: tuple[str, str], pauli: tuple[str, str]) -> bool:
    return all(p in ("I", b) for p, b in zip(pauli, setting))


# ----------------------------------------------------------------------------- simulation


def wavefunction(program: Program, n_qubits: int) -> np.ndarray:
    """pyquil's NumPy wavefunction simulator: amplitudes [2^n], qubit 0 the most significant bit."""
    sim = NumpyWavefunctionSimulator(n_qubits)
    sim.do_program(program)
    return np.asarray(sim.wf).reshape(-1)


@dataclass
class Distribution:
    """Measured bitstrings with weights: counts / shots, or exact probabilities (shots None)."""

    bits: np.ndarray  # [K, n] 0/1
    weights: np.ndarray  # [K]
    shots: int | None

    def parity_mean(self, cols: list[int]) -> tuple[float, float]:
        """<prod Z> over `cols` and its standard error (0 when exact)."""
        m, se = self.parity_means((tuple(cols),))
        return float(m[0]), float(se[0])

    def parity_means(self, col_sets: tuple[tuple[int, ...], ...]) -> tuple[np.ndarray, np.ndarray]:
        """<prod Z> over each set of columns at once, and the standard errors (0 when exact)."""
        bits = np.ascontiguousarray(self.bits, dtype=np.int64)
        m = self.weights @ _parity_signs(bits.tobytes(), bits.shape, col_sets)
        se = np.zeros_like(m) if self.shots is None else np.sqrt(np.maximum(1 - m * m, 0.0) / self.shots)
        return m, se


@functools.lru_cache(maxsize=4096)
def _parity_signs(bits: bytes, shape: tuple[int, int], col_sets: tuple[tuple[int, ...], ...]) -> np.ndarray:
    """[outcomes, sets] signs (-1)^(sum of the set's bits) of each outcome (cached: the simulators'
    outcome tables repeat)."""
    table = np.frombuffer(bits, dtype=np.int64).reshape(shape)
    signs = np.ones((shape[0], len(col_sets)))
    for f, cols in enumerate(col_sets):
        if cols:
            signs[:, f] = 1 - 2 * (table[:, list(cols)].sum(1) % 2)
    return signs


def exact_distribution(program: Program, n_qubits: int) -> Distribution:
    probs = np.abs(wavefunction(program, n_qubits)) ** 2
    bits = np.array(list(itertools.product((0, 1), repeat=n_qubits)))
    return Distribution(bits, probs, None)


def sampled_distribution(program: Program, n_qubits: int, shots: int, rng: np.random.Generator) -> Distribution:
    """Exact probabilities from the wavefunction, then multinomial shots."""
    exact = exact_distribution(program, n_qubits)
    p = np.clip(exact.weights, 0, None)
    counts = rng.multinomial(shots, p / p.sum())
    keep = counts > 0
    return Distribution(exact.bits[keep], counts[keep] / shots, shots)


def counts_distribution(bits: np.ndarray) -> Distribution:
    """From raw bitstrings [shots, n] (e.g. a QVM/QPU readout)."""
    uniq, counts = np.unique(np.asarray(bits, dtype=int), axis=0, return_counts=True)
    return Distribution(uniq, counts / len(bits), len(bits))


# ----------------------------------------------------------------------------- estimators


def estimate_spin_dots(dists: dict[str, Distribution], pairs: tuple[tuple[int, int], ...]
                       ) -> tuple[np.ndarray, np.ndarray]:
    """<S_a.S_b> = (<XX> + <YY> + <ZZ>) / 4 per pair of columns, from the X, Y and Z settings."""
    vals, ses = [], []
    for a, b in pairs:
        total, var = 0.0, 0.0
        for basis in BASES:
            m, se = dists[basis].parity_mean([a, b])
            total += m  # both qubits carry the same basis-rotation sign: the product's is +1
            var += se * se
        vals.append(total / 4)
        ses.append(np.sqrt(var) / 4)
    return np.array(vals), np.array(ses)


@cache
def _feature_plan(feats: tuple[int, ...], settings: tuple[tuple[str, str], ...]
                  ) -> tuple[tuple[tuple[str, str], tuple[int, ...], tuple[tuple[int, ...], ...], np.ndarray], ...]:
    """Per setting: the features it measures, their columns and their basis-rotation signs."""
    plan: dict[tuple[str, str], list[tuple[int, tuple[int, ...], float]]] = {}
    for idx in feats:
        if idx == 0:
            continue
        pauli = ("IXYZ"[idx // 4], "IXYZ"[idx % 4])
        setting = next(s for s in settings if covers(s, pauli))
        cols = tuple(k for k in range(2) if pauli[k] != "I")
        plan.setdefault(setting, []).append((idx, cols, float(np.prod([_sign(pauli[k]) for k in cols]))))
    return tuple((s, tuple(i for i, _, _ in v), tuple(c for _, c, _ in v), np.array([g for _, _, g in v]))
                 for s, v in plan.items())


def estimate_features(dists: dict[tuple[str, str], Distribution], feats: tuple[int, ...]
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Pauli expectations [16] (and standard errors) of a 2-qubit state from its settings."""
    f = np.zeros(16)
    se = np.zeros(16)
    f[0] = 1.0
    for setting, idx, cols, sign in _feature_plan(tuple(feats), tuple(sorted(dists))):
        m, s = dists[setting].parity_means(cols)
        f[list(idx)], se[list(idx)] = sign * m, s
    return f, se


def run_pair(key, query, layout: str, orientation: str = "QK", shots: int | None = None,
             rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(<S1.S3>, <S2.S4>) and standard errors of one pair on pyquil's wavefunction simulator.

    shots None: exact (from the wavefunction's probabilities); else multinomial shots.
    """
    rng = rng or np.random.default_rng(0)

    def dist(program: Program, n: int) -> Distribution:
        return exact_distribution(program, n) if shots is None else sampled_distribution(program, n, shots, rng)

    if layout == "4q":
        d = {b: dist(pair_program_4q(key, query, orientation, b), 4) for b in BASES}
        return estimate_spin_dots(d, ((0, 2), (1, 3)))
    if layout == "line6":
        d = {b: dist(pair_program_line6(key, query, orientation, b), 6) for b in BASES}
        (a1, b1), (a2, b2) = LINE6_OBSERVABLES
        return estimate_spin_dots(d, ((a1 - 1, b1 - 1), (a2 - 1, b2 - 1)))
    if layout == "factorized":
        ks, qs = feature_support(orientation)
        st = factorized_settings(orientation)
        fk, sk = estimate_features({s: dist(state_program(key, s), 2) for s in st["key"]}, ks)
        fq, sq = estimate_features({s: dist(state_program(query, s), 2) for s in st["query"]}, qs)
        return combine_features(fk, sk, fq, sq, orientation)
    raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")


def combine_features(fk: np.ndarray, sk: np.ndarray, fq: np.ndarray, sq: np.ndarray, orientation: str = "QK"
                     ) -> tuple[np.ndarray, np.ndarray]:
    """e_k = fK^T C_k fQ, with first-order error propagation (features treated as independent);
    features [..., 16] with any matching leading dims give [..., 2]."""
    c = coupling_matrices(orientation)
    e = np.einsum("...a,kab,...b->...k", fk, c, fq)
    grad_k = np.einsum("kab,...b->...ka", c, fq)
    grad_q = np.einsum("...a,kab->...kb", fk, c)
    var = (grad_k**2 * sk[..., None, :] ** 2).sum(-1) + (grad_q**2 * sq[..., None, :] ** 2).sum(-1)
    return e, np.sqrt(var)
