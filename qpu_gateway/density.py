"""Noise gate by gate: a density-matrix simulation of a slot's native program with the chip's
calibrated channel on every native gate where it acts (issue 42, item 3).

The folded model (qpu_gateway/fidelity.py `chip_noise`) multiplies every gate's depolarising keep
into one channel of the whole slot: every Pauli term of the outcome shrinks by the product over
all gates. Here each gate's channel acts on its own qubits, right after the gate, so a term
shrinks only by the gates whose errors reach its support through the rest of the circuit:

- RX(+-pi/2) on q: a one-qubit depolarising channel of average fidelity `fRB_simultaneous` (a
  call drives every placement at once), else `fRB`; RZ is a frame change, exact;
- CZ on (a, b): a two-qubit depolarising channel of fidelity `fCZ`;
- XY(theta) on (a, b): the same with `fXY`. The ISA calibrates XY at theta = pi only (its
  `parameter_values`); Rigetti makes every XY(theta) with one calibrated pulse of a fixed duration
  whose phase sets theta (Abrams et al., "Implementation of XY entangling gates with a single
  calibrated pulse", Nature Electronics 3, 744, 2020), so the measured fidelity is that of each
  angle's gate, XY(pi/2) included: a model, stated, not a measurement of XY(pi/2);
- readout: qubit q reads 1 for 0 with p01[q] and 0 for 1 with p10[q]: 1 - fRO both ways from the
  ISA (it gives one readout fidelity per qubit), or the two rates a chip file gives.

A depolarising channel of keep p on m qubits maps rho to p rho + (1 - p) (I / 2^m) x Tr_m(rho)
(`depolarize`). The state is a tensor [C, 2, ..., 2 (k row axes), 2, ..., 2 (k column axes)],
batched over circuits whose native programs have the same gates on the same qubits (their
angles may differ): `probabilities`. The independent reference in the tests applies the same
channels as Pauli-Kraus sums of full 2^k x 2^k matrices.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from qpu_gateway.fidelity import depolarising_keep, rx_fidelity
from qpu_gateway.native import rx, rz, xy_matrix
from qpu_gateway.topology import Chip

Op = tuple[str, float, tuple[int, ...]]
_CZ = np.diag([1, 1, 1, -1]).astype(complex)


def gate_keep(chip: Chip, name: str, qubits: tuple[int, ...]) -> float:
    """The depolarising keep of one native gate from the chip's calibration (1: no error known)."""
    if name == "RX":
        return depolarising_keep(rx_fidelity(chip, qubits[0]), 1)
    if name in ("CZ", "XY"):
        return depolarising_keep(chip.gate_fidelity(qubits[0], qubits[1], name) or 1.0, 2)
    return 1.0


def readout_flips(chip: Chip, placement: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """(p01 [k], p10 [k]): a chip file's `p01` / `p10` per qubit where it gives them, else 1 - fRO."""
    p01, p10 = [], []
    for q in placement:
        sym = 1.0 - (chip.qubit_fidelity(q, "fRO") or 1.0)
        a, b = chip.qubit_fidelity(q, "p01"), chip.qubit_fidelity(q, "p10")
        p01.append(sym if a is None else a)
        p10.append(sym if b is None else b)
    return np.array(p01), np.array(p10)


def initial_state(c: int, k: int) -> np.ndarray:
    rho = np.zeros((c,) + (2,) * (2 * k), dtype=complex)
    rho[(slice(None),) + (0,) * (2 * k)] = 1.0
    return rho


def apply_gate(rho: np.ndarray, u: np.ndarray, axes: Sequence[int], k: int) -> np.ndarray:
    """rho -> U rho U^dagger for U [C or 1, 2^m, 2^m] on the (0-based) qubit axes `axes`."""
    m = len(axes)
    c = rho.shape[0]
    u = np.broadcast_to(u.reshape(-1, 2**m, 2**m), (c, 2**m, 2**m))
    rows = [1 + a for a in axes]
    cols = [1 + k + a for a in axes]
    t = np.moveaxis(rho, rows, range(1, m + 1))  # the gate's row axes first
    shape = t.shape
    t = np.einsum("cij,cj...->ci...", u, t.reshape(c, 2**m, -1)).reshape(shape)
    t = np.moveaxis(t, range(1, m + 1), rows)
    t = np.moveaxis(t, cols, range(1, m + 1))  # then its column axes: rho U^dagger
    shape = t.shape
    t = np.einsum("cij,cj...->ci...", u.conj(), t.reshape(c, 2**m, -1)).reshape(shape)
    return np.moveaxis(t, range(1, m + 1), cols)


def depolarize(rho: np.ndarray, axes: Sequence[int], keep: float, k: int) -> np.ndarray:
    """keep rho + (1 - keep) (I / 2^m on `axes`) x (rho traced over `axes`)."""
    if keep >= 1.0:
        return rho
    m = len(axes)
    rows = [1 + a for a in axes]
    cols = [1 + k + a for a in axes]
    t = np.moveaxis(rho, rows + cols, range(1, 2 * m + 1))
    d = 2**m
    flat = t.reshape(rho.shape[0], d, d, -1)
    traced = np.einsum("ciir->cr", flat)  # over the gate's qubits
    mixed = np.einsum("ij,cr->cijr", np.eye(d) / d, traced).reshape(t.shape)
    out = keep * t + (1 - keep) * mixed
    return np.moveaxis(out, range(1, 2 * m + 1), rows + cols)


def _unitaries(name: str, angles: np.ndarray) -> np.ndarray:
    """[C, 2^m, 2^m] of native gate `name` at per-circuit `angles` [C]."""
    if name == "RZ":
        return np.stack([rz(float(t)) for t in angles])
    if name == "RX":
        return np.stack([rx(float(t)) for t in angles])
    if name == "XY":
        return np.stack([xy_matrix(float(t)) for t in angles])
    if name == "CZ":
        return _CZ[None]
    raise ValueError(f"not a native gate: {name}")


def probabilities(programs: Sequence[Sequence[Op]], placement: Sequence[int], chip: Chip,
                  noisy: bool = True) -> np.ndarray:
    """Outcome probabilities [C, 2^k] (bit order: the placement's first qubit the most
    significant, as `slot_probabilities`) of C native programs on `placement`, each gate followed
    by its channel (`noisy`), before readout. Programs with the same gates on the same qubits
    (their angles apart) are simulated as one batch; a template's circuits mostly share a few
    such shapes (a rotation that vanishes drops its RZ)."""
    groups: dict[tuple[tuple[str, tuple[int, ...]], ...], list[int]] = {}
    for i, prog in enumerate(programs):
        groups.setdefault(tuple((name, qs) for name, _, qs in prog), []).append(i)
    out = np.zeros((len(programs), 2 ** len(placement)))
    for idx in groups.values():
        out[idx] = _batch([programs[i] for i in idx], placement, chip, noisy)
    return out


def _batch(programs: Sequence[Sequence[Op]], placement: Sequence[int], chip: Chip, noisy: bool) -> np.ndarray:
    """`probabilities` of programs of one shape."""
    shape = [(name, qs) for name, _, qs in programs[0]]
    k = len(placement)
    pos = {q: i for i, q in enumerate(placement)}
    c = len(programs)
    rho = initial_state(c, k)
    for j, (name, qs) in enumerate(shape):
        axes = [pos[q] for q in qs]
        rho = apply_gate(rho, _unitaries(name, np.array([prog[j][1] for prog in programs])), axes, k)
        if noisy:
            rho = depolarize(rho, axes, gate_keep(chip, name, qs), k)
    diag = np.einsum("cii->ci", rho.reshape(c, 2**k, 2**k)).real
    return np.clip(diag, 0.0, None)


def with_readout(p: np.ndarray, p01: np.ndarray, p10: np.ndarray) -> np.ndarray:
    """The read-out distribution [C, 2^k] of true outcome probabilities p through each qubit's
    confusion matrix [[1 - p01, p10], [p01, 1 - p10]] (columns: the true bit)."""
    c, size = p.shape
    k = int(round(math.log2(size)))
    t = p.reshape((c,) + (2,) * k)
    for q in range(k):
        m = np.array([[1 - p01[q], p10[q]], [p01[q], 1 - p10[q]]])
        t = np.moveaxis(np.tensordot(m, np.moveaxis(t, 1 + q, 0), axes=(1, 0)), 0, 1 + q)
    return t.reshape(c, size)
