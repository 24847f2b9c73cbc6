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
(`_simulate`). The state is a tensor [C, 2, ..., 2 (k row axes), 2, ..., 2 (k column axes)],
batched over circuits whose native programs have the same gates on the same positions of their
placements (their angles and qubits may differ): `probabilities_on`. The independent reference
in the tests applies the same channels as Pauli-Kraus sums of full 2^k x 2^k matrices.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from common.quantum.circuits import rotations
from qpu_gateway.fidelity import depolarising_keep, rx_fidelity
from qpu_gateway.topology import Chip

Op = tuple[str, float, tuple[int, ...]]
_CZ = np.diag([1, 1, 1, -1]).astype(complex)
_I2 = np.eye(2, dtype=complex)[None]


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


def _unitaries(name: str, angles: np.ndarray) -> np.ndarray:
    """[C, 2^m, 2^m] of native gate `name` at per-circuit `angles` [C] ([1, 4, 4] for CZ)."""
    if name in ("RZ", "RX"):
        return rotations(name, angles)
    if name == "CZ":
        return _CZ[None]
    if name == "XY":
        cos, sin = np.cos(angles / 2), np.sin(angles / 2)
        u = np.zeros((angles.shape[0], 4, 4), dtype=complex)
        u[:, 0, 0] = u[:, 3, 3] = 1.0
        u[:, 1, 1] = u[:, 2, 2] = cos
        u[:, 1, 2] = u[:, 2, 1] = 1j * sin
        return u
    raise ValueError(f"not a native gate: {name}")


def probabilities(programs: Sequence[Sequence[Op]], placement: Sequence[int], chip: Chip,
                  noisy: bool = True) -> np.ndarray:
    """Outcome probabilities [C, 2^k] (bit order: the placement's first qubit the most
    significant, as `slot_probabilities`) of C native programs on `placement`, each gate followed
    by its channel (`noisy`), before readout."""
    return probabilities_on(programs, [tuple(placement)] * len(programs), chip, noisy)


def probabilities_on(programs: Sequence[Sequence[Op]], placements: Sequence[Sequence[int]], chip: Chip,
                     noisy: bool = True) -> np.ndarray:
    """`probabilities` of program i on placements[i] (all of one size k). Programs with the same
    gates on the same positions of their placements (their angles and their qubits' calibrations
    apart) are simulated as one batch: the circuits of one template on several placements mostly
    share a few such shapes (a rotation that vanishes drops its RZ)."""
    k = len(placements[0]) if placements else 0
    groups: dict[tuple[tuple[str, tuple[int, ...]], ...], list[int]] = {}
    for i, (prog, pl) in enumerate(zip(programs, placements)):
        if len(pl) != k:
            raise ValueError("probabilities_on: placements of different sizes")
        pos = {q: j for j, q in enumerate(pl)}
        groups.setdefault(tuple((name, tuple(pos[q] for q in qs)) for name, _, qs in prog), []).append(i)
    keep_of: dict[tuple[str, tuple[int, ...]], float] = {}
    out = np.zeros((len(programs), 2**k))
    for shape, idx in groups.items():
        angles = np.array([[t for _, t, _ in programs[i]] for i in idx], dtype=float).reshape(len(idx), len(shape))
        keeps = None
        if noisy:
            keeps = np.ones_like(angles)
            for row, i in enumerate(idx):
                for j, (name, _, qs) in enumerate(programs[i]):
                    if (name, qs) not in keep_of:
                        keep_of[name, qs] = gate_keep(chip, name, qs)
                    keeps[row, j] = keep_of[name, qs]
        out[idx] = _simulate(shape, angles, keeps, k)
    return out


def _simulate(shape: Sequence[tuple[str, tuple[int, ...]]], angles: np.ndarray, keeps: np.ndarray | None,
              k: int) -> np.ndarray:
    """The diagonal [C, 2^k] of C circuits of one shape (gate j: `shape[j]` = (name, positions),
    angle angles[:, j], its channel's keep keeps[:, j]) from |0..0><0..0|.

    RZ is exact (a frame change, no channel) and diagonal: it commutes with every gate and channel
    on other qubits, so each RZ is multiplied into the next gate on its qubit, and those left at the
    end are dropped (a diagonal unitary does not change rho's diagonal). The state is the tensor
    [C, 2 (x 2k)] of rho's row bits then column bits, kept in whatever axis order the last gate left
    it: before each gate the axes are permuted so that the gate's row bits, then its column bits,
    come first (one copy), U is applied to the rows and U* to the columns by two batched matrix
    products, and the channel mixes the gate's block with its partial trace."""
    c = angles.shape[0]
    size = 2**k
    rho = np.zeros((c, size * size), dtype=complex)
    rho[:, 0] = 1.0
    order = list(range(2 * k))  # the label of each state axis: row bit q is q, column bit q is k + q
    pending: dict[int, np.ndarray] = {}  # position -> the product [C, 2, 2] of its RZs not yet applied
    for j, (name, axes) in enumerate(shape):
        u = _unitaries(name, angles[:, j])
        if name == "RZ":
            pending[axes[0]] = u if axes[0] not in pending else u @ pending[axes[0]]
            continue
        if any(a in pending for a in axes):  # the RZs before it, on its qubits
            before = [pending.pop(a, _I2) for a in axes]
            if len(before) == 2:
                before = [np.einsum("cij,ckl->cikjl", np.broadcast_to(before[0], (c, 2, 2)),
                                    np.broadcast_to(before[1], (c, 2, 2))).reshape(c, 4, 4)]
            u = u @ before[0]
        m = len(axes)
        d = 2**m
        want = [*axes, *(k + a for a in axes)]
        new = want + [label for label in order if label not in want]
        if new != order:
            rho = rho.reshape((c,) + (2,) * (2 * k)).transpose([0, *(1 + order.index(label) for label in new)])
            order = new
        x = np.matmul(u, rho.reshape(c, d, -1)).reshape(c, d, d, -1)  # U rho on the gate's row bits
        x = np.matmul(u.conj()[:, None], x)  # then rho U^dagger on its column bits
        if keeps is not None and (keeps[:, j] < 1.0).any():  # keep x + (1 - keep) I/d (x) Tr_gate(x)
            kp = keeps[:, j]
            traced = np.trace(x, axis1=1, axis2=2)  # [C, rest]
            x = kp[:, None, None, None] * x
            diag = np.arange(d)
            x[:, diag, diag, :] += ((1.0 - kp) / d)[:, None, None] * traced[:, None, :]
        rho = x
    rho = rho.reshape((c,) + (2,) * (2 * k))
    rho = rho.transpose([0, *(1 + order.index(label) for label in range(2 * k))]).reshape(c, size, size)
    return np.clip(np.einsum("cii->ci", rho).real, 0.0, None)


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
