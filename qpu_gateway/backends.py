"""Backends behind one interface: run one packed call, return one distribution per slot.

A call (:class:`Call`) is one program for the chip: up to `rounds` rounds, each filling the packer's
disjoint placements with one circuit each, in the chip's native gates on its real qubits, rounds
separated by an active RESET. Every slot's readout lands in its own `ro` bits.

- `exact`: the service answers jobs from the closed form without building circuits
  (`runs_circuits` is False); a call given to it directly (calibration, tests) returns each slot's
  exact probabilities, no shots.
- `sampled`: each slot's exact probabilities (pyquil's wavefunction simulator on the native
  program), multinomial shots, optional depolarising noise (per two-qubit gate, folded into a global
  depolarising channel of the slot) and readout error (p(0->1), p(1->0) per qubit), optionally
  symmetrised (X before readout on half the shots) for readout-error mitigation; with
  `Noise(chip=True, gates=True)` each circuit's native program is simulated as a density matrix
  with every gate's calibrated channel where it acts (qpu_gateway/density.py; slower: a compile
  and a density-matrix run per circuit).
- `pyquil`: pyquil's QuantumComputer path. On a simulator target (`pyqvm`) each slot runs on its
  own small PyQVM (placements are independent, and a PyQVM cannot hold the whole chip); on a QCS
  target (e.g. `Aspen-M-3`, with the user's QCS credentials) the whole call's program runs in one
  `qc.run`, the same code with a different target name.
"""

from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass, field
from functools import cache
from typing import Any

import numpy as np
from pyquil import Program
from pyquil.gates import MEASURE, RESET
from pyquil.quilatom import Qubit
from pyquil.quilbase import Declare, Gate

from common.errors import ConfigError
from common.quantum.circuits import (
    Distribution,
    batched_probabilities,
    counts_distribution,
    gate_list,
    template,
    template_width,
    wavefunction,
)
from common.quantum.statevector import Statevector
from qpu_gateway.density import probabilities as density_probabilities
from qpu_gateway.density import probabilities_on as density_probabilities_on
from qpu_gateway.density import readout_flips
from qpu_gateway.fidelity import chip_noise, template_native_ops
from qpu_gateway.native import NativeProgram, compile_native, compile_template, qubit_index, xy_matrix
from qpu_gateway.topology import Chip


@dataclass
class Slot:
    round: int
    placement: tuple[int, ...]
    native: NativeProgram
    ro_offset: int


@dataclass
class Call:
    layout: str
    slots: list[Slot] = field(default_factory=list)

    @property
    def ro_size(self) -> int:
        return sum(len(s.placement) for s in self.slots)

    def program(self, shots: int) -> Program:
        """The whole call as one native program on the chip's qubits (the QCS path)."""
        p = Program(Declare("ro", "BIT", self.ro_size))
        rounds = sorted({s.round for s in self.slots})
        for r in rounds:
            if r > 0:
                p += RESET()
            for s in self.slots:
                if s.round == r:
                    for ins in s.native.program.instructions:
                        if isinstance(ins, Gate):
                            p += ins
                    for k, q in enumerate(s.placement):
                        p += MEASURE(q, ("ro", s.ro_offset + k))
        p.wrap_in_numshots_loop(shots)
        return p


def build_call(layout: str, programs: list[Program], placements: list[tuple[int, ...]], chip: Chip) -> Call:
    """Fill the placements round by round with `programs` (logical circuits on qubits 0..k-1)."""
    call = Call(layout)
    offset = 0
    for n, prog in enumerate(programs):
        r, p = divmod(n, len(placements))
        plc = placements[p]
        nat = compile_native(prog, plc, chip, measure=False)
        call.slots.append(Slot(r, plc, nat, offset))
        offset += len(plc)
    return call


def _relabelled(slot: Slot) -> Program:
    m = {q: i for i, q in enumerate(slot.placement)}
    p = Program()
    for ins in slot.native.program.instructions:
        if isinstance(ins, Gate):
            p += Gate(ins.name, ins.params, [Qubit(m[qubit_index(q)]) for q in ins.qubits])
    return p


@cache
def _bit_table(k: int) -> np.ndarray:
    return np.array(list(itertools.product((0, 1), repeat=k)), dtype=np.int64)


def slot_probabilities(slot: Slot, initial: int = 0) -> np.ndarray:
    """Exact outcome probabilities [2^k] of a slot's native program (bit 0 = its first qubit),
    gate by gate with the NumPy statevector (pyquil's simulator gives the same, tested, at ~5x the
    cost: its per-gate deprecation wrappers dominate), from basis state `initial` (0: all |0>)."""
    k = len(slot.placement)
    pos = {q: i + 1 for i, q in enumerate(slot.placement)}
    sv = Statevector(k)
    if initial:
        sv.psi[:] = 0
        sv.psi[initial] = 1.0
    for name, t, qubits in slot.native.ops:
        qs = [pos[q] for q in qubits]
        if name == "RZ":
            sv.rz(qs[0], t)
        elif name == "RX":
            sv.rx(qs[0], t)
        elif name == "CZ":
            sv.cz(*qs)
        elif name == "XY":
            sv.apply(xy_matrix(t), qs)
        else:
            raise ValueError(f"not a native gate: {name}")
    p = np.abs(sv.psi) ** 2
    return p / p.sum()


def slot_probabilities_pyquil(slot: Slot) -> np.ndarray:
    """The same from pyquil's wavefunction simulator (the reference in tests)."""
    k = len(slot.placement)
    p = np.abs(wavefunction(_relabelled(slot), k)) ** 2
    return p / p.sum()


def gate_probabilities(tasks: list[Any], placements: list[tuple[int, ...]], chip: Chip) -> np.ndarray:
    """Outcome probabilities [C, 2^k] of tasks' circuits, each compiled to the chip's native gates
    on its placement and simulated with each gate's channel (qpu_gateway/density.py), the circuits
    of one native shape in one batch whatever their placements."""
    native = [compile_template(gate_list(template(*task.template), task.angle_map(), pl), chip)
              for task, pl in zip(tasks, placements)]
    return density_probabilities_on(native, placements, chip)


class Backend:
    name = "base"
    runs_circuits = True
    simulates = False  # True: `run_tasks` simulates the circuits from their templates (no programs built)
    chip: Chip | None = None  # the chip whose calls `run` gets (set by the gateway and the calibration)

    def run(self, call: Call, shots: int) -> list[Distribution]:
        raise NotImplementedError

    def run_tasks(self, tasks: list[Any], placements: list[tuple[int, ...]], chip: Chip, shots: int,
                  rounds: list[int] | None = None) -> list[Distribution]:
        raise NotImplementedError

    def describe(self) -> str:
        return self.name


class ExactBackend(Backend):
    name = "exact"
    runs_circuits = False

    def run(self, call: Call, shots: int) -> list[Distribution]:
        out = []
        for s in call.slots:
            k = len(s.placement)
            out.append(Distribution(_bit_table(k), slot_probabilities(s), None))
        return out


@dataclass
class Noise:
    p01: float = 0.0  # readout: P(read 1 | 0)
    p10: float = 0.0  # readout: P(read 0 | 1)
    depolarizing: float = 0.0  # per two-qubit gate
    symmetrize: bool = False  # X before readout on half the shots (readout-error mitigation)
    chip: bool = False  # the chip's calibration instead (qpu_gateway/fidelity.py `chip_noise`)
    gates: bool = False  # with `chip`: each gate's channel where it acts (qpu_gateway/density.py), not folded

    def check(self) -> Noise:
        for name in ("p01", "p10", "depolarizing"):
            v = getattr(self, name)
            if not 0.0 <= v < 0.5:
                raise ConfigError(f"noise {name} = {v} must be in [0, 0.5)")
        if self.gates and not self.chip:
            raise ConfigError("gate-by-gate noise comes from the chip's calibration (--noise chip-gates)")
        return self


@dataclass
class SlotNoise:
    """The noise one circuit meets on one placement: it runs free of a depolarising error with
    probability `keep` (else its outcome is uniform), qubit k of the placement reads 1 for 0 with
    probability p01[k] and 0 for 1 with p10[k], and (after an active RESET: rounds after the
    first) starts in |1> with probability reset[k]."""

    keep: float
    p01: np.ndarray
    p10: np.ndarray
    reset: np.ndarray


def with_reset_errors(probabilities: Any, p0: np.ndarray, reset: np.ndarray) -> np.ndarray:
    """Outcome probabilities [C, 2^k] when qubit q of circuit c starts in |1> with reset[c, q]:
    to first order (at most one failed reset per circuit; the rest of the mass uniform).
    `probabilities(initial)` gives the circuits' probabilities from basis state `initial`."""
    if not reset.any():
        return p0
    k = reset.shape[1]
    ok = np.prod(1 - reset, axis=1, keepdims=True)
    p = ok * p0
    total = ok.copy()
    for q in range(k):
        if not reset[:, q].any():
            continue
        w = reset[:, q:q + 1] * ok / (1 - reset[:, q:q + 1])
        p = p + w * probabilities(1 << (k - 1 - q))
        total = total + w
    return p + (1 - total) / p0.shape[1]


def _readout(p: np.ndarray, k: int, p01: np.ndarray, p10: np.ndarray) -> np.ndarray:
    """Outcome probabilities [C, 2^k] after independent readout flips per circuit and qubit."""
    t = p.reshape((p.shape[0],) + (2,) * k)
    for q in range(k):
        a, b = np.moveaxis(t, q + 1, 1)[:, 0], np.moveaxis(t, q + 1, 1)[:, 1]
        shape = (-1,) + (1,) * (k - 1)
        e01, e10 = p01[:, q].reshape(shape), p10[:, q].reshape(shape)
        t = np.moveaxis(np.stack([(1 - e01) * a + e10 * b, e01 * a + (1 - e10) * b], 1), 1, q + 1)
    return t.reshape(p.shape[0], -1)


def _multinomial(rng: np.random.Generator, shots: int, p: np.ndarray) -> np.ndarray:
    p = np.clip(p, 0.0, None)
    return rng.multinomial(shots, p / p.sum(1, keepdims=True))


class SampledBackend(Backend):
    """Simulated shots. `run_tasks` (the gateway's path) simulates all circuits of one template at
    once (circuits.batched_probabilities on the logical circuit: the native program on the chip
    equals it up to a global phase, tested), then the slot's noise, then batched multinomial shots;
    `run` does a packed call's native programs slot by slot (readout calibration, the reference).
    The noise of a slot comes from its native gates: the manual `Noise` parameters, or with
    `Noise(chip=True)` the chip's calibration (qpu_gateway/fidelity.py)."""

    name = "sampled"
    simulates = True

    def __init__(self, noise: Noise | None = None, seed: int = 0) -> None:
        self.noise = (noise or Noise()).check()
        self.rng = np.random.default_rng(seed)
        self._noise: dict[tuple[Any, ...], SlotNoise] = {}  # per template, placement, chip and round > 0

    def describe(self) -> str:
        n = self.noise
        if n.chip:
            how = "gate by gate" if n.gates else "folded per slot"
            return f"sampled (noise from the chip's calibration, {how}{', symmetrised readout' * n.symmetrize})"
        return (f"sampled (readout p01={n.p01}, p10={n.p10}, depolarizing {n.depolarizing}/2q gate"
                f"{', symmetrised' if n.symmetrize else ''})")

    @property
    def noiseless(self) -> bool:
        n = self.noise
        return not (n.chip or n.p01 or n.p10 or n.depolarizing)

    def slot_noise(self, native: list[tuple[str, float, tuple[int, ...]]], placement: tuple[int, ...], chip: Chip,
                   round_: int = 0) -> SlotNoise:
        """The noise of native gates `native` on `placement` in round `round_` of a call."""
        k = len(placement)
        n = self.noise
        if n.chip:
            if not chip.calibrated:
                raise ConfigError(f"--noise chip: {chip.name} carries no calibration (an ISA or a chip file with "
                                  "fidelities)")
            keep, p01, p10, reset = chip_noise(native, placement, chip)
            if n.gates:  # the gates' channels act in the simulation itself; readout as the chip gives it
                keep = 1.0
                p01, p10 = readout_flips(chip, placement)
            return SlotNoise(keep, p01, p10, reset if round_ > 0 else np.zeros(k))
        g = sum(1 for name, _, _ in native if name in ("CZ", "XY"))
        return SlotNoise((1 - n.depolarizing) ** g, np.full(k, n.p01), np.full(k, n.p10), np.zeros(k))

    def _template_noise(self, tkey: Any, placement: tuple[int, ...], chip: Chip, round_: int) -> SlotNoise:
        key = (tkey, placement, chip.name, id(chip), round_ > 0)
        if key not in self._noise:
            self._noise[key] = self.slot_noise(template_native_ops(tkey, placement, chip), placement, chip, round_)
        return self._noise[key]

    def _shots(self, p: np.ndarray, k: int, p01: np.ndarray, p10: np.ndarray, shots: int) -> np.ndarray:
        """Counts [C, 2^k] of `shots` readouts of probabilities p with readout flips."""
        if not (p01.any() or p10.any()):
            return _multinomial(self.rng, shots, p)
        if self.noise.symmetrize:  # X before readout on half the shots: flips swap roles there
            return (_multinomial(self.rng, shots // 2, _readout(p, k, p10, p01))
                    + _multinomial(self.rng, shots - shots // 2, _readout(p, k, p01, p10)))
        return _multinomial(self.rng, shots, _readout(p, k, p01, p10))

    def run_tasks(self, tasks: list[Any], placements: list[tuple[int, ...]], chip: Chip, shots: int,
                  rounds: list[int] | None = None) -> list[Distribution]:
        """Distributions of `tasks` (jobs.Task), task i on `placements[i]` in round `rounds[i]`."""
        out: list[Distribution | None] = [None] * len(tasks)
        groups: dict[Any, list[int]] = {}
        for i, t in enumerate(tasks):
            groups.setdefault(t.template, []).append(i)
        for key, idx in groups.items():
            ops = template(*key)
            k = template_width(key[0])
            maps = [tasks[i].angle_map() for i in idx]
            angles = {role: np.stack([m[role] for m in maps]) for role in maps[0]}
            if self.noise.gates:  # each circuit's native program through its gates' channels
                p = gate_probabilities([tasks[i] for i in idx], [placements[i] for i in idx], chip)
            else:
                p = batched_probabilities(ops, k, angles)
            bits = _bit_table(k)
            if self.noiseless:
                counts = _multinomial(self.rng, shots, p)
            else:
                noise = [self._template_noise(key, placements[i], chip, rounds[i] if rounds else 0) for i in idx]
                p = with_reset_errors(functools.partial(batched_probabilities, ops, k, angles), p,
                                      np.stack([x.reset for x in noise]))
                keep = np.array([x.keep for x in noise])[:, None]
                p = keep * p + (1 - keep) / p.shape[1]
                counts = self._shots(p, k, np.stack([x.p01 for x in noise]), np.stack([x.p10 for x in noise]), shots)
            for row, i in enumerate(idx):
                out[i] = Distribution(bits, counts[row] / shots, shots)
        return [d for d in out if d is not None]

    def run(self, call: Call, shots: int) -> list[Distribution]:
        return [self._sample(s, shots) for s in call.slots]

    def _sample(self, slot: Slot, shots: int) -> Distribution:
        """One slot, shot by shot: the per-shot reference of `run_tasks`' batched noise."""
        k = len(slot.placement)
        if self.noise.gates:
            p = density_probabilities([slot.native.ops], slot.placement, self._chip())[0]
        else:
            p = slot_probabilities(slot)
        bits = _bit_table(k)
        if self.noiseless:
            return counts_distribution(bits[self.rng.choice(p.size, size=shots, p=p)])
        x = self.slot_noise(slot.native.ops, slot.placement, self._chip(), slot.round)
        p = with_reset_errors(lambda b: slot_probabilities(slot, b)[None], p[None], x.reset[None])[0]
        p = x.keep * p + (1 - x.keep) / p.size
        bits = bits[self.rng.choice(p.size, size=shots, p=p / p.sum())]
        if x.p01.any() or x.p10.any():
            flip_mask = np.zeros_like(bits)
            if self.noise.symmetrize:
                flip_mask[: shots // 2] = 1  # X before readout on half the shots, undone after
            physical = bits ^ flip_mask
            u = self.rng.random(bits.shape)
            err = np.where(physical == 1, u < x.p10[None, :], u < x.p01[None, :])
            bits = (physical ^ err) ^ flip_mask
        return counts_distribution(bits)

    def _chip(self) -> Chip:
        if self.chip is None:
            raise ConfigError("the sampled backend's noisy per-slot path needs its chip (SampledBackend.chip)")
        return self.chip


class PyquilBackend(Backend):
    """pyquil's QuantumComputer: `pyqvm` (offline simulator) or a QCS QPU name (credentials needed)."""

    name = "pyquil"

    def __init__(self, target: str = "pyqvm") -> None:
        self.target = target
        self._qcs: Any = None  # pyquil QuantumComputer, made on first use

    def describe(self) -> str:
        return f"pyquil ({self.target})"

    def run(self, call: Call, shots: int) -> list[Distribution]:
        from pyquil import get_qc

        if self.target != "pyqvm":  # a real QPU: the whole packed program in one call
            if self._qcs is None:
                self._qcs = get_qc(self.target)
            bits = self._qcs.run(call.program(shots)).get_register_map()["ro"]
            assert bits is not None
            return [counts_distribution(bits[:, s.ro_offset:s.ro_offset + len(s.placement)]) for s in call.slots]
        out = []
        for s in call.slots:
            k = len(s.placement)
            qc = get_qc(f"{k}q-pyqvm")
            p = Program(Declare("ro", "BIT", k)) + _relabelled(s)
            for i in range(k):
                p += MEASURE(i, ("ro", i))
            p.wrap_in_numshots_loop(shots)
            ro = qc.run(p).get_register_map()["ro"]
            assert ro is not None
            out.append(counts_distribution(ro))
        return out


def make_backend(name: str, noise: Noise | None = None, seed: int = 0, target: str = "pyqvm") -> Backend:
    if name == "exact":
        return ExactBackend()
    if name == "sampled":
        return SampledBackend(noise, seed)
    if name == "pyquil":
        return PyquilBackend(target)
    raise ConfigError(f"unknown backend {name!r} (exact, sampled or pyquil)")
