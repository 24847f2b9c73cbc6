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

import itertools
import warnings
from dataclasses import dataclass
from functools import cache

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

from common.wire.protocol import LAYOUTS  # noqa: E402  (re-exported: the names live in one place)

BASES = "XYZ"


def _rotate_to_z(p: Program, q: int, basis: str) -> None:
    """Append the rotation after which a Z measurement on q measures `basis` (up to the Y sign)."""
    if basis == "X":
        p += H(q)
    elif basis == "Y":
        p += RX(np.pi / 2, q)
    elif basis not in ("Z", "I"):
        raise ValueError(f"basis must be X, Y, Z or I, got {basis!r}")


def _sign(basis: str) -> float:
    return RX_HALF_PI_Y_SIGN if basis == "Y" else 1.0


def prepare_state(p: Program, q1: int, q2: int, angles) -> None:
    """exp(-i a Z_q1 X_q2) RY_q1(t1) RY_q2(t2) |00>."""
    t1, t2, a = (float(x) for x in angles)
    p += RY(t1, q1)
    p += RY(t2, q2)
    p += H(q2)
    p += CNOT(q1, q2)
    p += RZ(2 * a, q2)
    p += CNOT(q1, q2)
    p += H(q2)


def pair_program_4q(key, query, orientation: str = "QK", basis: str | None = None,
                    qubits: tuple[int, int, int, int] = (0, 1, 2, 3)) -> Program:
    """The 4-qubit pair circuit on `qubits` (logical 1..4), optionally rotated for a setting."""
    p = Program()
    prepare_state(p, qubits[0], qubits[1], key)
    prepare_state(p, qubits[2], qubits[3], query)
    for c, t in ORIENTATIONS[orientation]:
        p += CNOT(qubits[c - 1], qubits[t - 1])
    if basis is not None:
        for q in qubits:
            _rotate_to_z(p, q, basis)
    return p


def pair_program_line6(key, query, orientation: str = "QK", basis: str | None = None,
                       qubits: tuple[int, ...] = (0, 1, 2, 3, 4, 5)) -> Program:
    """The paper's 6-qubit line layout on `qubits` (positions 1..6)."""
    p = Program()
    prepare_state(p, qubits[0], qubits[1], query)
    prepare_state(p, qubits[2], qubits[3], key)
    prepare_state(p, qubits[4], qubits[5], query)
    for c, t in LINE6_CNOTS[orientation]:
        p += CNOT(qubits[c - 1], qubits[t - 1])
    if basis is not None:
        for q in qubits[1:5]:
            _rotate_to_z(p, q, basis)
    return p


def state_program(angles, setting: tuple[str, str] | None = None, qubits: tuple[int, int] = (0, 1)) -> Program:
    """A key or query state alone (factorized layout), rotated for a two-qubit setting."""
    p = Program()
    prepare_state(p, qubits[0], qubits[1], angles)
    if setting is not None:
        _rotate_to_z(p, qubits[0], setting[0])
        _rotate_to_z(p, qubits[1], setting[1])
    return p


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
        if not cols:
            return 1.0, 0.0
        signs = 1 - 2 * (self.bits[:, cols].sum(1) % 2)
        m = float((signs * self.weights).sum())
        se = 0.0 if self.shots is None else float(np.sqrt(max(0.0, 1 - m * m) / self.shots))
        return m, se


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


def estimate_features(dists: dict[tuple[str, str], Distribution], feats: tuple[int, ...]
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Pauli expectations [16] (and standard errors) of a 2-qubit state from its settings."""
    f = np.zeros(16)
    se = np.zeros(16)
    f[0] = 1.0
    for idx in feats:
        if idx == 0:
            continue
        pauli = ("IXYZ"[idx // 4], "IXYZ"[idx % 4])
        setting = next(s for s in dists if covers(s, pauli))
        cols = [k for k in range(2) if pauli[k] != "I"]
        m, s = dists[setting].parity_mean(cols)
        sign = np.prod([_sign(pauli[k]) for k in cols])
        f[idx], se[idx] = sign * m, s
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
    """e_k = fK^T C_k fQ, with first-order error propagation (features treated as independent)."""
    c = coupling_matrices(orientation)
    e = np.einsum("a,kab,b->k", fk, c, fq)
    grad_k = np.einsum("kab,b->ka", c, fq)
    grad_q = np.einsum("a,kab->kb", fk, c)
    var = (grad_k**2 * sk**2).sum(1) + (grad_q**2 * sq**2).sum(1)
    return e, np.sqrt(var)
