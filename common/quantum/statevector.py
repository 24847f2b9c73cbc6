"""A plain statevector simulator (NumPy): the independent reference for every other path.

Schrödinger picture, gate by gate, on 4 or 6 qubits (any n works). Qubits are 1-based; qubit 1
is the most significant bit of the basis index.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from common.quantum.paulis import ORIENTATIONS, X, Y, Z


class Statevector:
    def __init__(self, n: int) -> None:
        self.n = n
        self.psi = np.zeros(2**n, dtype=complex)
        self.psi[0] = 1.0

    def apply(self, gate: np.ndarray, qubits: Sequence[int]) -> None:
        """Apply a 2^k x 2^k matrix to the given (1-based) qubits, the first the most significant."""
        self._apply(gate, qubits)

    def _apply(self, gate: np.ndarray, qubits: Sequence[int]) -> None:
        k = len(qubits)
        t = self.psi.reshape([2] * self.n)
        axes = [q - 1 for q in qubits]
        t = np.moveaxis(t, axes, range(k))
        shape = t.shape
        t = (gate @ t.reshape(2**k, -1)).reshape(shape)
        self.psi = np.moveaxis(t, range(k), axes).reshape(-1)

    def ry(self, q: int, theta: float) -> None:
        c, s = np.cos(theta / 2), np.sin(theta / 2)
        self._apply(np.array([[c, -s], [s, c]], dtype=complex), [q])

    def rx(self, q: int, theta: float) -> None:
        c, s = np.cos(theta / 2), np.sin(theta / 2)
        self._apply(np.array([[c, -1j * s], [-1j * s, c]]), [q])

    def rz(self, q: int, theta: float) -> None:
        self._apply(np.diag([np.exp(-0.5j * theta), np.exp(0.5j * theta)]), [q])

    def zx(self, q1: int, q2: int, alpha: float) -> None:
        """exp(-i alpha Z_q1 X_q2)."""
        g = np.kron(Z, X)
        self._apply(np.cos(alpha) * np.eye(4) - 1j * np.sin(alpha) * g, [q1, q2])

    def cnot(self, control: int, target: int) -> None:
        m = np.eye(4, dtype=complex)[[0, 1, 3, 2]]
        self._apply(m, [control, target])

    def cz(self, a: int, b: int) -> None:
        self._apply(np.diag([1, 1, 1, -1]).astype(complex), [a, b])

    def expect(self, paulis: dict[int, np.ndarray]) -> float:
        """<psi| prod_q P_q |psi> for single-qubit matrices on the given qubits."""
        phi = Statevector(self.n)
        phi.psi = self.psi.copy()
        for q, p in paulis.items():
            phi._apply(p, [q])
        return float(np.real(np.vdot(self.psi, phi.psi)))

    def spin_dot(self, a: int, b: int) -> float:
        return sum(self.expect({a: p, b: p}) for p in (X, Y, Z)) / 4

    def probabilities(self) -> np.ndarray:
        return np.abs(self.psi) ** 2


def prepare_pair(sv: Statevector, q1: int, q2: int, angles: Sequence[float]) -> None:
    """Two-qubit key/query state exp(-i a Z X) Ry(t1) Ry(t2) |00> on qubits q1, q2."""
    t1, t2, a = angles
    sv.ry(q1, t1)
    sv.ry(q2, t2)
    sv.zx(q1, q2, a)


def pair_circuit_4q(key: Sequence[float], query: Sequence[float], orientation: str = "QK") -> Statevector:
    sv = Statevector(4)
    prepare_pair(sv, 1, 2, key)
    prepare_pair(sv, 3, 4, query)
    for c, t in ORIENTATIONS[orientation]:
        sv.cnot(c, t)
    return sv


def reference_pair_expectations(key: Sequence[float], query: Sequence[float], orientation: str = "QK"
                                ) -> tuple[float, float]:
    """(<S1.S3>, <S2.S4>) by direct simulation of the 4-qubit circuit."""
    sv = pair_circuit_4q(key, query, orientation)
    return sv.spin_dot(1, 3), sv.spin_dot(2, 4)


# line6: positions 1..6 = (query copy A q1, query copy A q2, key q1, key q2, query copy B q1,
# query copy B q2); CNOTs only on neighbouring positions. The 4-qubit CNOT (c, t) between a key
# qubit and a query qubit maps to the copy adjacent to that key qubit: key q1 (pos 3) neighbours
# pos 2 (copy A q2); key q2 (pos 4) neighbours pos 5 (copy B q1).
LINE6_CNOTS: dict[str, tuple[tuple[int, int], tuple[int, int]]] = {
    # 4q pair (4->1) is query q2 -> key q1: positions 2 -> 3; (2->3) is key q2 -> query q1: 4 -> 5.
    "QK": ((2, 3), (4, 5)),
    # 1->4 (key q1 -> query q2): 3 -> 2; 2->3 (key q2 -> query q1): 4 -> 5.
    "KK": ((3, 2), (4, 5)),
    # 1->4: 3 -> 2; 3->2 (query q1 -> key q2): 5 -> 4.
    "KQ": ((3, 2), (5, 4)),
    # 4->1: 2 -> 3; 3->2: 5 -> 4.
    "QQ": ((2, 3), (5, 4)),
}
LINE6_OBSERVABLES = ((3, 5), (4, 2))  # e1 ~ S(key q1).S(copy B q1), e2 ~ S(key q2).S(copy A q2)


def line6_circuit(key: Sequence[float], query: Sequence[float], orientation: str = "QK") -> Statevector:
    sv = Statevector(6)
    prepare_pair(sv, 1, 2, query)
    prepare_pair(sv, 3, 4, key)
    prepare_pair(sv, 5, 6, query)
    for c, t in LINE6_CNOTS[orientation]:
        sv.cnot(c, t)
    return sv


def reference_line6_expectations(key: Sequence[float], query: Sequence[float], orientation: str = "QK"
                                 ) -> tuple[float, float]:
    """What the paper's SWAP-free 6-qubit layout measures: S(3).S(5) and S(4).S(2)."""
    sv = line6_circuit(key, query, orientation)
    (a1, b1), (a2, b2) = LINE6_OBSERVABLES
    return sv.spin_dot(a1, b1), sv.spin_dot(a2, b2)
