"""QPU gateway: chips, packing against brute force, native programs against the logical circuits."""

from __future__ import annotations

import itertools
import math
import random

import numpy as np
import pytest
from pyquil import Program
from pyquil.quilatom import Qubit
from pyquil.quilbase import Gate

from common.errors import ConfigError
from common.quantum.circuits import pair_program_4q, pair_program_line6, state_program, wavefunction
from qpu_gateway.native import _H, _X, check_native, compile_native, native_1q, rx, ry, rz, zyz
from qpu_gateway.packing import SIZES, pack, placements
from qpu_gateway.topology import Chip, from_user, line, load_chip, square_lattice


def _random_chip(n: int, p: float, seed: int) -> Chip:
    r = random.Random(seed)
    edges = {(a, b): frozenset({"CZ"}) for a, b in itertools.combinations(range(n), 2) if r.random() < p}
    return Chip(f"random-{seed}", frozenset(range(n)), edges)


def _brute_force(chip: Chip, layout: str) -> int:
    cands = [frozenset(p) for p in placements(chip, layout)]
    best = 0

    def rec(i: int, used: frozenset, k: int) -> None:
        nonlocal best
        best = max(best, k)
        for j in range(i, len(cands)):
            if not cands[j] & used:
                rec(j + 1, used | cands[j], k + 1)
    rec(0, frozenset(), 0)
    return best


def _is_valid(chip: Chip, layout: str, plc: tuple[int, ...]) -> bool:
    need = {"line6": [(i, i + 1) for i in range(5)], "4q": [(0, 1), (1, 2), (2, 3), (3, 0)],
            "factorized": [(0, 1)]}[layout]
    return len(set(plc)) == SIZES[layout] and all(chip.has_edge(plc[a], plc[b]) for a, b in need)


@pytest.mark.parametrize("layout", ["line6", "4q", "factorized"])
def test_packing_is_valid_and_optimal_on_small_graphs(layout: str) -> None:
    for seed in range(12):
        chip = _random_chip(9 + seed % 4, 0.35 if layout != "4q" else 0.5, seed)
        pk = pack(chip, layout)
        used = [q for p in pk.placements for q in p]
        assert len(used) == len(set(used))  # vertex-disjoint
        assert all(_is_valid(chip, layout, p) for p in pk.placements)
        assert pk.optimal and pk.count == _brute_force(chip, layout), (seed, pk.describe())


def test_aspen8_respects_dead_qubits_and_isa_gates() -> None:
    chip = load_chip("aspen-8")
    assert len(chip.qubits) == 30 and 10 not in chip.qubits and 31 not in chip.qubits
    assert chip.edge_gates(1, 2) == {"XY"} and chip.edge_gates(0, 7) == {"CZ"}
    assert chip.edge_gates(2, 15) == {"CZ", "XY"}
    assert not chip.has_edge(10, 11)  # qubit 10 is dead
    line6 = pack(chip, "line6")
    assert line6.count == 5 and line6.optimal  # the paper's five 6-qubit lines
    assert pack(chip, "factorized").count == 15 and pack(chip, "4q").count == 2
    lattice = pack(square_lattice(7, 12), "line6")
    assert lattice.count == 14 and lattice.utilisation == 1.0


def test_user_chip_files_and_errors(tmp_path) -> None:
    (tmp_path / "c.txt").write_text("# a triangle\n0 1 CZ\n1 2 XY\n0 2\n")
    chip = from_user(tmp_path / "c.txt")
    assert chip.edge_gates(1, 2) == {"XY"} and chip.edge_gates(0, 2) == {"CZ"}
    (tmp_path / "c.json").write_text('{"qubits": [0, 1, 2], "edges": [[0, 1, ["CZ", "XY"]], [1, 2]]}')
    assert from_user(tmp_path / "c.json").edge_gates(0, 1) == {"CZ", "XY"}
    (tmp_path / "bad.txt").write_text("0 1 CNOT\n")
    with pytest.raises(ConfigError, match="unknown two-qubit gates"):
        from_user(tmp_path / "bad.txt")
    with pytest.raises(ConfigError):
        load_chip("square:7by12")
    assert line(6).edges == [(i, i + 1) for i in range(5)]


def test_native_identities() -> None:
    rng = np.random.default_rng(3)
    for _ in range(200):
        u = rx(rng.uniform(-4, 4)) @ ry(rng.uniform(-4, 4)) @ rz(rng.uniform(-4, 4))
        phi, theta, lam = zyz(u)
        v = rz(phi) @ ry(theta) @ rz(lam)
        assert abs(abs(np.trace(v.conj().T @ u)) - 2) < 1e-9
        m = np.eye(2, dtype=complex)
        for g in native_1q(u, 0):
            m = {"RZ": rz, "RX": rx}[g.name](complex(g.params[0]).real) @ m
        assert abs(abs(np.trace(m.conj().T @ u)) - 2) < 1e-9
    # CZ from two XY(pi/2) (see qpu_gateway.native)
    def xy(t: float) -> np.ndarray:
        c, s = math.cos(t / 2), math.sin(t / 2)
        return np.array([[1, 0, 0, 0], [0, c, 1j * s, 0], [0, 1j * s, c, 0], [0, 0, 0, 1]])
    i2 = np.eye(2)
    xb = np.kron(i2, _X)
    hh = np.kron(_H, _H)
    u = hh @ xb @ xy(math.pi / 2) @ xb @ xy(math.pi / 2) @ hh @ np.kron(rz(math.pi / 2), rz(math.pi / 2))
    cz = np.diag([1, 1, 1, -1])
    assert abs(abs(np.trace(cz.conj().T @ u)) - 4) < 1e-12


def _physical_wavefunction(program: Program, qubits: tuple[int, ...]) -> np.ndarray:
    m = {q: i for i, q in enumerate(qubits)}
    p = Program()
    for ins in program.instructions:
        if isinstance(ins, Gate):
            p += Gate(ins.name, ins.params, [Qubit(m[int(q.index)]) for q in ins.qubits])
    return wavefunction(p, len(qubits))


@pytest.mark.parametrize("chip_name", ["aspen-8", "square:3x4"])
def test_native_programs_equal_the_logical_circuits(chip_name: str) -> None:
    chip = load_chip(chip_name)
    rng = np.random.default_rng(7)
    for layout, k in (("line6", 6), ("4q", 4), ("factorized", 2)):
        for plc in pack(chip, layout).placements[:6]:
            for basis in (None, "X", "Y", "Z"):
                key, query = rng.uniform(-3, 3, 3), rng.uniform(-3, 3, 3)
                orient = ["QK", "KK", "KQ", "QQ"][int(rng.integers(4))]
                if layout == "line6":
                    logical = pair_program_line6(key, query, "QK", basis)
                elif layout == "4q":
                    logical = pair_program_4q(key, query, orient, basis)
                else:
                    logical = state_program(key, None if basis is None else (basis, "X"))
                nat = compile_native(logical, plc, chip)
                check_native(nat.program, chip)
                a = wavefunction(logical, k)
                b = _physical_wavefunction(nat.program, plc)
                assert abs(abs(np.vdot(a, b)) - 1) < 1e-9, (layout, plc, basis)
    if chip_name == "aspen-8":  # an XY-only edge is compiled with XY gates and no CZ on it
        plc = (14, 15, 2, 1, 16, 17)
        nat = compile_native(pair_program_line6([0.1, 0.2, 0.3], [0.4, 0.5, 0.6]), plc, chip)
        assert nat.two_qubit["XY"] > 0
        check_native(nat.program, chip)


def test_check_native_rejects_foreign_gates_and_edges() -> None:
    from pyquil.gates import CNOT, CZ, RX, XY
    chip = load_chip("aspen-8")
    for bad in (Program(CNOT(0, 1)), Program(RX(0.3, 0)), Program(CZ(1, 2)), Program(XY(1.0, 0, 7)),
                Program(RX(math.pi / 2, 10))):
        with pytest.raises(ValueError):
            check_native(bad, chip)
