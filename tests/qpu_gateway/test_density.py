"""qpu_gateway/density.py against an independent density-matrix reference: full 2^k x 2^k gate
matrices built column by column with the plain statevector, each channel a Pauli-Kraus sum, on
every Aspen-8 placement of every layout; noiseless, it is the statevector's distribution."""

from __future__ import annotations

import itertools
from functools import cache, reduce

import numpy as np
import pytest
from pyquil import Program

from common.quantum.circuits import program_from, template
from common.quantum.paulis import X, Y, Z
from common.quantum.statevector import Statevector
from qpu_gateway.backends import Slot, slot_probabilities
from qpu_gateway.density import gate_keep, probabilities, readout_flips, with_readout
from qpu_gateway.native import NativeProgram, compile_native, rx, rz, xy_matrix
from qpu_gateway.packing import placements
from qpu_gateway.topology import load_chip

CHIP = load_chip("aspen-8")
I2 = np.eye(2, dtype=complex)
CZ = np.diag([1, 1, 1, -1]).astype(complex)
LAYOUTS = {"line6": ("line6", ("key", "query")), "4q": ("4q", ("key", "query")), "factorized": ("state", ("state",))}


@cache
def _units(axes: tuple[int, ...], k: int) -> np.ndarray:
    """[d, d, 2^k, 2^k]: each matrix unit |i><j| of the gate's d = 2^m space embedded on `axes`,
    column by column through the plain statevector (a gate's full matrix: sum_ij g_ij units_ij)."""
    d = 2 ** len(axes)
    out = np.zeros((d, d, 2**k, 2**k), dtype=complex)
    for i, j in itertools.product(range(d), repeat=2):
        unit = np.zeros((d, d), dtype=complex)
        unit[i, j] = 1.0
        for col in range(2**k):
            sv = Statevector(k)
            sv.psi[:] = 0
            sv.psi[col] = 1.0
            sv._apply(unit, [a + 1 for a in axes])  # a matrix unit is not unitary: the raw product
            out[i, j, :, col] = sv.psi
    return out


def _full(gate: np.ndarray, axes: list[int], k: int) -> np.ndarray:
    return np.tensordot(gate, _units(tuple(axes), k), axes=([0, 1], [0, 1]))


@cache
def _paulis(axes: tuple[int, ...], k: int) -> tuple[np.ndarray, ...]:
    """Every Pauli string on `axes` as a full matrix, the identity first."""
    return tuple(_full(reduce(np.kron, combo), list(axes), k)
                 for combo in itertools.product((I2, X, Y, Z), repeat=len(axes)))


def _pauli_kraus(axes: list[int], keep: float, k: int) -> list[np.ndarray]:
    """The depolarising channel of `keep` on `axes` as sqrt(w_P) P over the 4^m Paulis."""
    m = len(axes)
    return [np.sqrt(keep + (1 - keep) / 4**m if n == 0 else (1 - keep) / 4**m) * p
            for n, p in enumerate(_paulis(tuple(axes), k))]


def reference(ops: list, placement: tuple[int, ...], noisy: bool = True) -> np.ndarray:
    k = len(placement)
    pos = {q: i for i, q in enumerate(placement)}
    rho = np.zeros((2**k, 2**k), dtype=complex)
    rho[0, 0] = 1.0
    for name, t, qs in ops:
        g = rz(t) if name == "RZ" else rx(t) if name == "RX" else CZ if name == "CZ" else xy_matrix(t)
        axes = [pos[q] for q in qs]
        u = _full(g, axes, k)
        rho = u @ rho @ u.conj().T
        if noisy:
            rho = sum(kr @ rho @ kr.conj().T for kr in _pauli_kraus(axes, gate_keep(CHIP, name, qs), k))
    return np.real(np.diag(rho))


def _native(layout: str, placement: tuple[int, ...], rng: np.random.Generator, setting: object = "Z") -> list:
    lay, roles = LAYOUTS[layout]
    setting = ("X", "Y") if lay == "state" else setting
    prog = program_from(template(lay, "QK", setting), {r: rng.uniform(-3, 3, 3) for r in roles})
    return compile_native(prog, placement, CHIP, measure=False).ops


@pytest.mark.parametrize("layout", ["line6", "4q", "factorized"])
def test_every_aspen8_placement_matches_the_reference_within_1e10(layout: str) -> None:
    rng = np.random.default_rng(7)
    found = placements(CHIP, layout)
    assert found
    for placement in found:
        ops = _native(layout, placement, rng)
        got = probabilities([ops], placement, CHIP)[0]
        want = reference(ops, placement)
        assert np.max(np.abs(got - want)) < 1e-10, placement
        assert abs(got.sum() - 1) < 1e-10
        clean = probabilities([ops], placement, CHIP, noisy=False)[0]
        assert np.max(np.abs(clean - reference(ops, placement, noisy=False))) < 1e-10


def test_noiseless_it_is_the_statevectors_distribution_and_a_batch_is_its_circuits() -> None:
    rng = np.random.default_rng(3)
    placement = placements(CHIP, "line6")[0]
    programs = [_native("line6", placement, rng) for _ in range(6)]
    programs += [[(n, t + 0.1 if n == "RZ" else t, q) for n, t, q in programs[0]]]  # the same shape as the first
    assert len({tuple((n, q) for n, _, q in p) for p in programs}) < len(programs)
    batch = probabilities(programs, placement, CHIP)  # in batches by shape, rows in order
    for row, ops in zip(batch, programs):
        assert np.max(np.abs(row - probabilities([ops], placement, CHIP)[0])) < 1e-12
        sv = slot_probabilities(Slot(0, placement, NativeProgram(Program(), placement, ops=ops), 0))
        assert np.max(np.abs(probabilities([ops], placement, CHIP, noisy=False)[0] - sv)) < 1e-10


def test_gate_noise_shrinks_a_term_only_by_the_gates_that_reach_it() -> None:
    """RX(pi) on qubit a (two RX(pi/2)) and RX(pi/2) on b: <Z_a> = -1 noiselessly, shrunk by a's two
    channels only (keep_a^2), where the folded model shrinks it by every gate's (keep_a^2 keep_b)."""
    a, b = next(iter(sorted(CHIP.gates)))
    ops = [("RX", np.pi / 2, (a,)), ("RX", np.pi / 2, (a,)), ("RX", np.pi / 2, (b,))]
    p = probabilities([ops], (a, b), CHIP)[0]
    keep_a, keep_b = gate_keep(CHIP, "RX", (a,)), gate_keep(CHIP, "RX", (b,))
    z_a = (p[0] + p[1]) - (p[2] + p[3])
    assert abs(z_a - (-keep_a**2)) < 1e-12 and keep_b < 1 and abs(z_a - (-keep_a**2 * keep_b)) > 1e-4


def test_readout_applies_each_qubits_confusion_matrix() -> None:
    rng = np.random.default_rng(1)
    p = rng.random((3, 8))
    p /= p.sum(1, keepdims=True)
    p01, p10 = np.array([0.01, 0.05, 0.1]), np.array([0.03, 0.0, 0.2])
    got = with_readout(p, p01, p10)
    want = np.zeros_like(p)
    for true, read in itertools.product(range(8), range(8)):
        w = 1.0
        for q in range(3):
            t, r = (true >> (2 - q)) & 1, (read >> (2 - q)) & 1  # qubit 0 the most significant bit
            w *= (1 - p01[q] if r == 0 else p01[q]) if t == 0 else (p10[q] if r == 0 else 1 - p10[q])
        want[:, read] += w * p[:, true]
    assert np.max(np.abs(got - want)) < 1e-14
    sym01, sym10 = readout_flips(CHIP, placements(CHIP, "4q")[0])
    assert np.array_equal(sym01, sym10)  # the ISA gives one readout fidelity per qubit


def test_the_sampled_backend_runs_gate_by_gate_noise_through_the_density_simulation() -> None:
    """`Noise(chip=True, gates=True)`: a task's pre-readout distribution is its native program's
    density-matrix simulation (the reference's), the readout the chip's flips, no folded keep."""
    from qpu_gateway.backends import Noise, SampledBackend
    from qpu_gateway.jobs import Task

    backend = SampledBackend(Noise(chip=True, gates=True), seed=0)
    rng = np.random.default_rng(5)
    found = placements(CHIP, "line6")[:3]
    tasks = [Task(0, "pair", 0, i, i, "Z", "line6", "QK", rng.uniform(-3, 3, 6)) for i in range(3)]
    seen: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    backend._shots = lambda p, k, p01, p10, shots: (seen.append((p, p01, p10)), np.zeros_like(p, dtype=int))[1]
    backend.run_tasks(tasks, found, CHIP, 100)
    (p, p01, p10), = seen
    for row, task, placement in zip(p, tasks, found):
        ops = compile_native(task.program, placement, CHIP, measure=False).ops
        assert np.max(np.abs(row - reference(ops, placement))) < 1e-10
    want01 = np.stack([readout_flips(CHIP, pl)[0] for pl in found])
    assert np.array_equal(p01, want01) and np.array_equal(p10, want01)
    with pytest.raises(Exception, match="chip-gates"):
        Noise(gates=True).check()


def test_the_readout_calibration_accounts_for_its_preparation_pulses_under_gate_noise() -> None:
    """Under gate-by-gate noise the |1> preparation's two RX(pi/2) pulses depolarise the state read;
    the calibration takes them out: its flip rates are the chip's 1 - fRO (to sampling error), where
    the folded model's plain estimate overstates them (by the slot's whole keep)."""
    from qpu_gateway.backends import Noise, SampledBackend
    from qpu_gateway.calibration import calibrate_readout

    shots = 100_000
    got = calibrate_readout(SampledBackend(Noise(chip=True, gates=True), seed=2), CHIP, shots)
    folded = calibrate_readout(SampledBackend(Noise(chip=True), seed=2), CHIP, shots)
    assert got is not None and folded is not None
    true = {q: 1.0 - (CHIP.qubit_fidelity(q, "fRO") or 1.0) for q in got.eps}
    err = max(abs(got.eps[q] - true[q]) for q in got.eps)
    assert err < 0.004  # a few standard errors of 100,000 shots (0.0007 at a 5 % flip rate)
    over = [folded.eps[q] - true[q] for q in got.eps]  # the folded model's plain estimate
    assert sum(over) / len(over) > 0.008  # overstated by the preparation's errors (0.016 here)
