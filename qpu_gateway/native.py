"""Compile the logical layout programs to a chip's native gates on its real qubits (no quilc).

Native gate set (Rigetti): RX(+-pi/2), RZ(theta), MEASURE, and on each edge whichever
two-qubit gate the ISA offers there, CZ or XY(theta).

- Single-qubit gates between two-qubit gates are multiplied into one 2x2 unitary per qubit and
  emitted as `RZ(lam) RX(-pi/2) RZ(-theta) RX(pi/2) RZ(phi)` (time order) from its ZYZ Euler
  angles U ~ RZ(phi) RY(theta) RZ(lam), using RY(theta) = RX(pi/2) RZ(-theta) RX(-pi/2)
  (conjugating Z by RX(pi/2) gives -Y). Diagonal unitaries become one RZ.
- CNOT(c, t) = H_t CZ(c, t) H_t.
- On an XY-only edge (or where the chip's calibration rates two XY gates above one CZ:
  `two_qubit_choice` below), CZ is built from two XY(pi/2): with XY(theta) = exp(i theta/4 (XX + YY)),
  X_b XY(theta) X_b = exp(i theta/4 (XX - YY)), so K = X_b XY(pi/2) X_b XY(pi/2) = exp(i pi/4 XX);
  (H x H) K (H x H) = exp(i pi/4 ZZ), and exp(i pi/4 ZZ) (RZ(pi/2) x RZ(pi/2)) = e^{-i pi/4} CZ.
  The tests check every identity numerically and the compiled programs' wavefunctions.
"""

from __future__ import annotations

import cmath
import math
from dataclasses import dataclass, field

import numpy as np
from pyquil import Program
from pyquil.gates import CZ, MEASURE, RX, RZ, XY
from pyquil.quilbase import Declare, Gate

from common.errors import ConfigError
from qpu_gateway.topology import Chip

_I = np.eye(2, dtype=complex)
_H = np.array([[1, 1], [1, -1]], dtype=complex) / math.sqrt(2)
_X = np.array([[0, 1], [1, 0]], dtype=complex)


def two_qubit_choice(chip: Chip, a: int, b: int) -> str:
    """How a CZ is made on edge (a, b): `CZ` where offered, unless the chip rates two XY gates
    (the replacement) above one CZ; `XY` where only XY is offered."""
    gates = chip.edge_gates(a, b)
    if "CZ" not in gates:
        return "XY"
    if "XY" in gates:
        fcz, fxy = chip.gate_fidelity(a, b, "CZ"), chip.gate_fidelity(a, b, "XY")
        if fcz is not None and fxy is not None and fxy * fxy > fcz:
            return "XY"
    return "CZ"



def rx(t: float) -> np.ndarray:
    c, s = math.cos(t / 2), math.sin(t / 2)
    return np.array([[c, -1j * s], [-1j * s, c]])


def ry(t: float) -> np.ndarray:
    c, s = math.cos(t / 2), math.sin(t / 2)
    return np.array([[c, -s], [s, c]], dtype=complex)


def rz(t: float) -> np.ndarray:
    return np.diag([cmath.exp(-0.5j * t), cmath.exp(0.5j * t)])


def xy_matrix(t: float) -> np.ndarray:
    """Quil's XY(theta) = exp(i theta/4 (XX + YY)) on (a, b), basis |ab> = 00, 01, 10, 11."""
    c, s = math.cos(t / 2), math.sin(t / 2)
    return np.array([[1, 0, 0, 0], [0, c, 1j * s, 0], [0, 1j * s, c, 0], [0, 0, 0, 1]])


ONE_QUBIT = {"RX": lambda p: rx(p[0]), "RY": lambda p: ry(p[0]), "RZ": lambda p: rz(p[0]), "H": lambda p: _H,
             "X": lambda p: _X, "I": lambda p: _I}


def zyz(u: np.ndarray) -> tuple[float, float, float]:
    """(phi, theta, lam) with u = e^{i g} RZ(phi) RY(theta) RZ(lam)."""
    v = u / cmath.sqrt(np.linalg.det(u))
    theta = 2 * math.atan2(abs(v[1, 0]), abs(v[0, 0]))
    if abs(v[0, 0]) < 1e-12:
        s, d = 0.0, 2 * cmath.phase(v[1, 0])
    elif abs(v[1, 0]) < 1e-12:
        s, d = 2 * cmath.phase(v[1, 1]), 0.0
    else:
        s, d = 2 * cmath.phase(v[1, 1]), 2 * cmath.phase(v[1, 0])
    return (s + d) / 2, theta, (s - d) / 2


def _wrap(t: float) -> float:
    return (t + math.pi) % (2 * math.pi) - math.pi


def native_1q_ops(u: np.ndarray, tol: float = 1e-10) -> list[tuple[str, float]]:
    """(name, angle) of the RZ/RX(+-pi/2) gates (time order) equal to u up to a global phase."""
    phi, theta, lam = zyz(u)
    if abs(_wrap(theta)) < tol:
        t = _wrap(phi + lam)
        return [] if abs(t) < tol else [("RZ", t)]
    out = []
    if abs(_wrap(lam)) > tol:
        out.append(("RZ", _wrap(lam)))
    out += [("RX", -math.pi / 2), ("RZ", _wrap(-theta)), ("RX", math.pi / 2)]
    if abs(_wrap(phi)) > tol:
        out.append(("RZ", _wrap(phi)))
    return out


def native_1q(u: np.ndarray, q: int, tol: float = 1e-10) -> list[Gate]:
    """RZ/RX(+-pi/2) gates (time order) equal to u up to a global phase."""
    return [(RZ if name == "RZ" else RX)(t, q) for name, t in native_1q_ops(u, tol)]


@dataclass
class NativeProgram:
    program: Program
    qubits: tuple[int, ...]  # physical qubits in the order of the logical qubits
    two_qubit: dict[str, int] = field(default_factory=dict)  # CZ / XY counts
    one_qubit: int = 0
    ops: list[tuple[str, float, tuple[int, ...]]] = field(default_factory=list)  # the gates as plain tuples


def qubit_index(q: object) -> int:
    """The index of a pyquil qubit argument (a Qubit, or an int in some pyquil versions)."""
    return q if isinstance(q, int) else int(q.index)  # type: ignore[attr-defined]


class _Builder:
    """Accumulates one-qubit rotations per qubit and emits them as native RZ/RX only when a
    two-qubit gate or the end needs them; CZ where the edge offers it, else two XY(pi/2)."""

    def __init__(self, chip: Chip, emit: bool = True) -> None:
        self.chip = chip
        self.emit = emit  # False: the gates as plain tuples only (`ops`), no pyquil program
        self.pend: dict[int, np.ndarray] = {}
        self.out = Program()
        self.counts: dict[str, int] = {"CZ": 0, "XY": 0}
        self.ops: list[tuple[str, float, tuple[int, ...]]] = []
        self.n1 = 0

    def one(self, q: int, m: np.ndarray) -> None:
        self.pend[q] = m @ self.pend.get(q, _I)

    def flush(self, q: int) -> None:
        m = self.pend.pop(q, None)
        if m is not None:
            for name, t in native_1q_ops(m):
                if self.emit:
                    self.out.inst((RZ if name == "RZ" else RX)(t, q))
                self.ops.append((name, t, (q,)))
                self.n1 += 1

    def _two(self, name: str, theta: float, a: int, b: int) -> None:
        if self.emit:
            self.out.inst(CZ(a, b) if name == "CZ" else XY(theta, a, b))
        self.ops.append((name, theta, (a, b)))

    def cz(self, a: int, b: int) -> None:
        gates = self.chip.edge_gates(a, b)
        if not gates:
            raise ConfigError(f"no coupler between qubits {a} and {b} on {self.chip.name}")
        self.flush(a)
        self.flush(b)
        if two_qubit_choice(self.chip, a, b) == "CZ":
            self._two("CZ", 0.0, a, b)
            self.counts["CZ"] += 1
            return
        for q in (a, b):  # no CZ on this edge (or two XY rate better): two XY(pi/2) with rotations around them
            self.one(q, rz(math.pi / 2))
            self.one(q, _H)
        self.flush(a)
        self.flush(b)
        self._two("XY", math.pi / 2, a, b)
        self.one(b, _X)
        self.flush(b)
        self._two("XY", math.pi / 2, a, b)
        self.one(b, _X)
        self.one(a, _H)
        self.one(b, _H)
        self.counts["XY"] += 2

    def gate(self, ins: Gate, qubits: tuple[int, ...]) -> None:
        self.apply(ins.name, [qubits[qubit_index(q)] for q in ins.qubits], [float(complex(p).real) for p in ins.params])

    def apply(self, name: str, qs: list[int], params: list[float]) -> None:
        """One logical gate on physical qubits `qs`."""
        if name in ONE_QUBIT:
            self.one(qs[0], ONE_QUBIT[name](params))
        elif name == "CNOT":
            c, t = qs
            self.one(t, _H)
            self.cz(c, t)
            self.one(t, _H)
        elif name == "CZ":
            self.cz(*qs)
        else:
            raise ValueError(f"no native rule for {name}")

    def finish(self) -> None:
        for q in list(self.pend):
            self.flush(q)


def compile_native(logical: Program, qubits: tuple[int, ...], chip: Chip, measure: bool = True,
                   ro_offset: int = 0, declare: bool = True, ro_size: int | None = None) -> NativeProgram:
    """`logical` (RX, RY, RZ, H, X, CNOT on qubits 0..k-1) on the physical `qubits` of `chip`."""
    b = _Builder(chip)
    for ins in logical.instructions:
        if isinstance(ins, Declare):
            continue
        if not isinstance(ins, Gate):
            raise ValueError(f"cannot compile {ins}")
        b.gate(ins, qubits)
    b.finish()
    out = b.out
    if measure:
        size = ro_size if ro_size is not None else ro_offset + len(qubits)
        if declare:
            out = Program(Declare("ro", "BIT", size)) + out
        for k, q in enumerate(qubits):
            out.inst(MEASURE(q, ("ro", ro_offset + k)))
    return NativeProgram(out, tuple(qubits), b.counts, b.n1, b.ops)


def compile_template(gates: list[tuple[str, list[int], list[float]]],
                     chip: Chip) -> list[tuple[str, float, tuple[int, ...]]]:
    """The native gates (`NativeProgram.ops`, unmeasured) of a template's gates on physical qubits
    (common/quantum/circuits.py `gate_list`), by the same rules as `compile_native` but without
    building either pyquil program: what a simulating backend needs (tested equal to
    `compile_native`'s ops on every placement)."""
    b = _Builder(chip, emit=False)
    for name, qs, params in gates:
        b.apply(name, qs, params)
    b.finish()
    return b.ops


def check_native(program: Program, chip: Chip) -> None:
    """Raise ValueError unless every gate is native and every two-qubit gate sits on an edge offering it."""
    for ins in program.instructions:
        if not isinstance(ins, Gate):
            continue
        qs = [qubit_index(q) for q in ins.qubits]
        if any(q not in chip.qubits for q in qs):
            raise ValueError(f"{ins} uses a qubit that is not usable on {chip.name}")
        if ins.name == "RX":
            if not any(abs(complex(ins.params[0]).real - s * math.pi / 2) < 1e-9 for s in (1, -1)):
                raise ValueError(f"{ins}: RX only at +-pi/2")
        elif ins.name == "RZ":
            pass
        elif ins.name in ("CZ", "XY"):
            if ins.name not in chip.edge_gates(*qs):
                raise ValueError(f"{ins}: edge {qs} does not offer {ins.name}")
        else:
            raise ValueError(f"{ins}: not a native gate")
