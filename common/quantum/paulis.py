"""Pauli-string algebra by plain matrices: the derivations behind the analytic quantum heads.

Nothing here is a hand-typed constant table: the conjugations of the observables by the CNOT
layer, and of the key/query Paulis by the entangler exp(-i a Z x X), are computed numerically
from 2x2 matrices once, at import, and decomposed back into the Pauli basis by trace products.

Qubit 1 is the most significant (leftmost) factor of every Kronecker product.
"""

from __future__ import annotations

import itertools
from functools import reduce

import numpy as np

from common.wire.protocol import ORIENTATIONS as PROTOCOL_ORIENTATIONS

I2 = np.eye(2, dtype=complex)
X = np.array([[0, 1], [1, 0]], dtype=complex)
Y = np.array([[0, -1j], [1j, 0]], dtype=complex)
Z = np.array([[1, 0], [0, -1]], dtype=complex)
PAULI = (I2, X, Y, Z)
LABELS = "IXYZ"

ORIENTATIONS: dict[str, tuple[tuple[int, int], tuple[int, int]]] = {
    # (control, target) pairs, qubits numbered 1..4: 1,2 key; 3,4 query.
    "QK": ((4, 1), (2, 3)),
    "KK": ((1, 4), (2, 3)),
    "KQ": ((1, 4), (3, 2)),
    "QQ": ((4, 1), (3, 2)),
}
assert tuple(ORIENTATIONS) == PROTOCOL_ORIENTATIONS  # the names are the wire protocol's


def kron(*ms: np.ndarray) -> np.ndarray:
    return reduce(np.kron, ms)


def pauli_string(indices: tuple[int, ...]) -> np.ndarray:
    """Matrix of the Pauli string with per-qubit indices 0..3 (I, X, Y, Z)."""
    return kron(*(PAULI[i] for i in indices))


def cnot(n: int, control: int, target: int) -> np.ndarray:
    """CNOT on n qubits (1-based), as a dense matrix."""
    p0 = np.diag([1, 0]).astype(complex)
    p1 = np.diag([0, 1]).astype(complex)
    a = [I2] * n
    b = [I2] * n
    a[control - 1] = p0
    b[control - 1] = p1
    b[target - 1] = X
    return kron(*a) + kron(*b)


def decompose(m: np.ndarray, n: int, tol: float = 1e-12) -> dict[tuple[int, ...], complex]:
    """Coefficients of m in the n-qubit Pauli basis: m = sum_P c_P P."""
    out = {}
    for idx in itertools.product(range(4), repeat=n):
        c = np.trace(pauli_string(idx).conj().T @ m) / 2**n
        if abs(c) > tol:
            out[idx] = complex(c)
    return out


def spin_dot(n: int, a: int, b: int) -> np.ndarray:
    """S_a . S_b = (X_a X_b + Y_a Y_b + Z_a Z_b) / 4 on n qubits (1-based)."""
    total = np.zeros((2**n, 2**n), dtype=complex)
    for p in (1, 2, 3):
        idx = [0] * n
        idx[a - 1] = p
        idx[b - 1] = p
        total += pauli_string(tuple(idx))
    return total / 4


def observable_terms(orientation: str) -> list[list[tuple[float, int, int]]]:
    """For e1 = <S1.S3> and e2 = <S2.S4> after the CNOT layer: terms (coef, key_pauli, query_pauli).

    Heisenberg picture: <psi| U^dag O U |psi> with U the CNOT layer. U is Clifford, so U^dag O U
    is again a sum of Pauli strings; each string P_K (x) P_Q on the product input |K>|Q> has the
    expectation <K|P_K|K> <Q|P_Q|Q>. Pauli index of a two-qubit string = 4 * p_first + p_second.
    """
    u = np.eye(16, dtype=complex)
    for c, t in ORIENTATIONS[orientation]:
        u = cnot(4, c, t) @ u
    out = []
    for a, b in ((1, 3), (2, 4)):
        heis = u.conj().T @ spin_dot(4, a, b) @ u
        terms = []
        for idx, coef in decompose(heis, 4).items():
            assert abs(coef.imag) < 1e-12
            terms.append((coef.real, 4 * idx[0] + idx[1], 4 * idx[2] + idx[3]))
        out.append(sorted(terms, key=lambda t: (t[1], t[2])))
    return out


def entangler_rules() -> list[tuple[int, int, float]]:
    """How exp(-i a Z(x)X) acts on each two-qubit Pauli P (Heisenberg picture).

    With G = Z(x)X (G^2 = 1): if P commutes with G, U^dag P U = P; otherwise
    U^dag P U = cos(2a) P + sin(2a) Q with Q = -i P G, itself a Pauli string up to a sign.
    Returns per P (index 0..15): (P, Q or -1, sign of Q).
    """
    g = kron(Z, X)
    rules = []
    for p in range(16):
        pm = pauli_string((p // 4, p % 4))
        if np.allclose(pm @ g, g @ pm):
            rules.append((p, -1, 0.0))
            continue
        q = decompose(-1j * pm @ g, 2)
        ((qidx, coef),) = q.items()
        assert abs(coef.imag) < 1e-12 and abs(abs(coef.real) - 1) < 1e-12
        rules.append((p, 4 * qidx[0] + qidx[1], float(np.sign(coef.real))))
    return rules


def _rx_half_pi_y_sign() -> float:
    """RX(pi/2)^dag Z RX(pi/2) = s Y: a Z readout after RX(pi/2) measures s * Y."""
    u = np.cos(np.pi / 4) * I2 - 1j * np.sin(np.pi / 4) * X
    ((idx, coef),) = decompose(u.conj().T @ Z @ u, 1).items()
    assert idx == (2,) and abs(abs(coef) - 1) < 1e-12
    return float(coef.real)


RX_HALF_PI_Y_SIGN = _rx_half_pi_y_sign()
