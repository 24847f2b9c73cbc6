"""The sampled backend's batched path against the per-slot native path and independent references."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from common.quantum.circuits import (
    Distribution,
    batched_probabilities,
    pair_program_4q,
    pair_program_line6,
    state_program,
    template,
    wavefunction,
)
from common.quantum.statevector import line6_circuit, pair_circuit_4q
from common.wire.messages import QpuJob
from qpu_gateway.backends import Noise, SampledBackend, Slot, build_call, slot_probabilities
from qpu_gateway.core import Gateway
from qpu_gateway.jobs import PAIR_COLUMNS, exact_values, expand
from qpu_gateway.native import compile_native, two_qubit_choice
from qpu_gateway.packing import pack
from qpu_gateway.topology import Chip, load_chip

ORIENTS = ("QK", "KK", "KQ", "QQ")


def two_qubit_gates(ops: tuple, placement: tuple[int, ...], chip: Chip) -> int:
    """Native two-qubit gates of a template on a placement, counted from the template alone: a
    CNOT is one CZ, or two XY where native.py builds it from XY (an independent count)."""
    return sum((1 if two_qubit_choice(chip, placement[qs[0]], placement[qs[1]]) == "CZ" else 2)
               for name, qs, _ in ops if name == "CNOT")


@pytest.mark.parametrize("layout", ["4q", "line6"])
def test_batched_probabilities_equal_pyquil_and_the_statevector(layout: str) -> None:
    rng = np.random.default_rng(7)
    n = 4 if layout == "4q" else 6
    build = pair_program_4q if layout == "4q" else pair_program_line6
    for orient, basis in itertools.product(ORIENTS, (None, "X", "Y", "Z")):
        key, query = rng.uniform(-np.pi, np.pi, (9, 3)), rng.uniform(-np.pi, np.pi, (9, 3))
        p = batched_probabilities(template(layout, orient, basis), n, {"key": key, "query": query})
        for c in range(9):
            ref = np.abs(wavefunction(build(key[c], query[c], orient, basis), n)) ** 2
            np.testing.assert_allclose(p[c], ref, atol=1e-13)
            if basis is None:  # the plain NumPy statevector (an independent implementation)
                sv = (pair_circuit_4q if layout == "4q" else line6_circuit)(key[c], query[c], orient)
                np.testing.assert_allclose(p[c], sv.probabilities(), atol=1e-13)


def test_batched_state_probabilities_equal_pyquil() -> None:
    rng = np.random.default_rng(8)
    for setting in (None, *itertools.product("XYZ", "XYZ")):
        a = rng.uniform(-np.pi, np.pi, (6, 3))
        p = batched_probabilities(template("state", "QK", setting), 2, {"state": a})
        for c in range(6):
            np.testing.assert_allclose(p[c], np.abs(wavefunction(state_program(a[c], setting), 2)) ** 2, atol=1e-13)


@pytest.mark.parametrize("layout", ["line6", "4q", "factorized"])
def test_batched_equals_the_native_programs_on_every_placement(layout: str) -> None:
    """What the chip would run (native gates on real qubits, XY edges included) has the batched
    path's probabilities; the two-qubit gate count the noise uses is the native program's."""
    chip = load_chip("aspen-8")
    g = torch.Generator().manual_seed(2)
    job = QpuJob("b", layout, "KQ" if layout != "line6" else "QK", 100, 1e9, torch.rand(2, 3, 3, generator=g) * 6 - 3,
                 torch.rand(2, 3, 3, generator=g) * 6 - 3)
    tasks = expand(0, job)
    placements = pack(chip, layout).placements
    xy_edges = 0
    for n, t in enumerate(tasks):
        plc = placements[n % len(placements)]
        ops = template(*t.template)
        p = batched_probabilities(ops, len(plc), {k: v[None] for k, v in t.angle_map().items()})[0]
        nat = compile_native(t.program, plc, chip, measure=False)
        np.testing.assert_allclose(p, slot_probabilities(Slot(0, plc, nat, 0)), atol=1e-12)
        assert two_qubit_gates(ops, plc, chip) == sum(nat.two_qubit.values())
        xy_edges += nat.two_qubit["XY"]
    assert xy_edges > 0 or layout == "4q"  # Aspen-8's XY-only couplers are exercised


def _noisy_parities(layout: str, noise: Noise, shots: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(batched estimates, per-slot estimates, the model's expectation) of every task's parities."""
    chip = load_chip("aspen-8")
    g = torch.Generator().manual_seed(seed)
    job = QpuJob("b", layout, "QK", shots, 1e9, torch.rand(1, 2, 3, generator=g) * 6 - 3,
                 torch.rand(1, 2, 3, generator=g) * 6 - 3)
    tasks = expand(0, job)
    placements = pack(chip, layout).placements
    placed = [placements[n % len(placements)] for n in range(len(tasks))]
    backend = SampledBackend(noise, seed=seed)
    backend.chip = chip
    fast = backend.run_tasks(tasks, placed, chip, shots)
    call = build_call(layout, [t.program for t in tasks], placements, chip)
    slow = backend.run(call, shots)
    cols = PAIR_COLUMNS[layout] if layout != "factorized" else ((0,), (1,), (0, 1))
    eps = (noise.p01 + noise.p10) / 2  # symmetrised readout: a symmetric flip per qubit
    est_f, est_s, model = [], [], []
    for t, df, ds, plc in zip(tasks, fast, slow, placed):
        ops = template(*t.template)
        exact = Distribution(df.bits, batched_probabilities(ops, len(plc), {k: v[None] for k, v in
                                                                            t.angle_map().items()})[0], None)
        keep = (1 - noise.depolarizing) ** two_qubit_gates(ops, plc, chip)
        est_f.append(df.parity_means(cols)[0])
        est_s.append(ds.parity_means(cols)[0])
        model.append(exact.parity_means(cols)[0] * keep * np.array([(1 - 2 * eps) ** len(c) for c in cols]))
    return np.array(est_f), np.array(est_s), np.array(model)


@pytest.mark.parametrize("layout", ["line6", "factorized"])
def test_noisy_batched_shots_follow_the_noise_model_like_the_per_slot_path(layout: str) -> None:
    noise = Noise(p01=0.03, p10=0.07, depolarizing=0.02, symmetrize=True)
    shots = 40000
    fast, slow, model = _noisy_parities(layout, noise, shots, 11)
    bound = 5 / np.sqrt(shots)  # five standard errors of a parity mean (|m| <= 1)
    assert np.abs(fast - model).max() < bound and np.abs(slow - model).max() < bound
    assert np.abs(model).max() > 0.1  # not a vacuous comparison of zeros


def test_gateway_values_unchanged_by_the_batched_path() -> None:
    """Same job, exact closed form against both sampled paths: every value within 5 standard errors,
    the errors' spread that of the standard errors (z-scores of sd about 1: neither path's values
    nor its error bars changed)."""
    chip = load_chip("aspen-8")
    g = torch.Generator().manual_seed(4)
    for layout in ("line6", "4q", "factorized"):
        job = QpuJob("b", layout, "QK", 4000, 1e9, torch.rand(2, 3, 3, generator=g) * 6 - 3,
                     torch.rand(2, 3, 3, generator=g) * 6 - 3)
        for simulates in (True, False):
            backend = SampledBackend(seed=1)
            backend.simulates = simulates
            gw = Gateway(chip, backend)
            p = gw.submit(job)
            gw.process_pending()
            r = p.reply
            assert r is not None and r.ok, r
            z = (r.values - exact_values(job)).abs() / r.stderr.clamp(min=1e-12)
            assert float(z.max()) < 5.0, (layout, simulates)
            assert 0.6 < float(z.pow(2).mean().sqrt()) < 1.4, (layout, simulates)
            assert r.stats["calls"] == -(-r.stats["circuits"] // gw.packing(layout).count)
