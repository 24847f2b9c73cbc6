"""What a chip's calibration says about a placement: its estimated success probability and noise.

A layout's circuit on a placement is compiled to native gates once (qpu_gateway/native.py, with
fixed generic angles: the gate list does not depend on the angles but for rotations that vanish),
and rated gate by gate from the chip's characteristics (qpu_gateway/topology.py):

- each two-qubit gate by its edge's fidelity (`fCZ`, or `fXY` for each of the two XY gates that
  replace a CZ where the edge offers no CZ, or where XY x XY beats CZ: native.py `two_qubit_choice`);
- each RX by the qubit's randomized-benchmarking fidelity (`fRB_simultaneous` when the ISA has it,
  since a call drives every placement at once, else `fRB`); RZ is a frame change (no error);
- each qubit whose bit the estimate reads by its readout fidelity `fRO`.

The score (estimated success probability) is the product of these fidelities; a characteristic
the chip lacks counts as 1. The noise model (`chip_noise`) turns the same numbers into the
sampled backend's channels: a gate of average fidelity F on d = 2^n dimensions is a depolarising
channel that keeps the state with probability (d F - 1) / (d - 1) (2F - 1 for one qubit, (4F - 1)/3
for two), folded into one depolarising channel of the slot as before (the product of the keeps:
an approximation that ignores where in the circuit the error struck); readout flips each way with
1 - fRO; after an active RESET (calls of several rounds) a qubit starts in |1> with 1 - fAR.
"""

from __future__ import annotations

from functools import cache

import numpy as np

from common.quantum.circuits import program_from, template
from qpu_gateway.jobs import PAIR_COLUMNS
from qpu_gateway.native import compile_native
from qpu_gateway.topology import Chip

GENERIC = {"key": (0.3, 0.7, 1.1), "query": (0.5, 0.9, 1.3), "state": (0.3, 0.7, 1.1)}

# positions of a placement whose bits the estimates read (the pair layouts' parity columns; both
# qubits of a factorized state)
READ = {**{lay: tuple(sorted({c for pair in cols for c in pair})) for lay, cols in PAIR_COLUMNS.items()},
        "factorized": (0, 1)}


def _template_layout(layout: str) -> str:
    return "state" if layout == "factorized" else layout


def native_ops(layout: str, placement: tuple[int, ...], chip: Chip) -> list[tuple[str, float, tuple[int, ...]]]:
    """The native gates (name, angle, physical qubits) of `layout`'s circuit on `placement`,
    measured in Z, with generic angles."""
    return _native_ops(layout, placement, _ChipKey(chip))


class _ChipKey:
    """A chip as a cache key (by name and identity: chips are not hashable)."""

    def __init__(self, chip: Chip) -> None:
        self.chip = chip

    def __hash__(self) -> int:
        return hash((self.chip.name, id(self.chip)))

    def __eq__(self, other: object) -> bool:
        return isinstance(other, _ChipKey) and other.chip is self.chip


def _native_ops(layout: str, placement: tuple[int, ...], key: _ChipKey) -> list[tuple[str, float, tuple[int, ...]]]:
    lay = _template_layout(layout)
    setting: str | tuple[str, str] = ("Z", "Z") if lay == "state" else "Z"
    return _template_native(lay, "QK", setting, placement, key)


def template_native_ops(tkey: tuple[str, str, str | tuple[str, str]], placement: tuple[int, ...],
                        chip: Chip) -> list[tuple[str, float, tuple[int, ...]]]:
    """The native gates of a circuit template (circuits.template's key) on `placement`, with
    generic angles: what the noise model rates for every circuit of that template there."""
    return _template_native(*tkey, placement, _ChipKey(chip))


@cache
def _template_native(lay: str, orientation: str, setting: str | tuple[str, str], placement: tuple[int, ...],
                     key: _ChipKey) -> list[tuple[str, float, tuple[int, ...]]]:

    roles = ("state",) if lay == "state" else ("key", "query")
    prog = program_from(template(lay, orientation, setting), {r: GENERIC[r] for r in roles})
    return compile_native(prog, placement, key.chip, measure=False).ops


def rx_fidelity(chip: Chip, q: int) -> float:
    f = chip.qubit_fidelity(q, "fRB_simultaneous")
    return f if f is not None else (chip.qubit_fidelity(q, "fRB") or 1.0)


def placement_score(chip: Chip, layout: str, placement: tuple[int, ...]) -> float:
    """The estimated success probability of `layout` on `placement` (module doc); 1.0 on a chip
    without calibration."""
    if not chip.calibrated:
        return 1.0
    score = 1.0
    for name, _, qs in native_ops(layout, placement, chip):
        if name in ("CZ", "XY"):
            score *= chip.gate_fidelity(qs[0], qs[1], name) or 1.0
        elif name == "RX":
            score *= rx_fidelity(chip, qs[0])
    for pos in READ[layout]:
        score *= chip.qubit_fidelity(placement[pos], "fRO") or 1.0
    return score


def depolarising_keep(fidelity: float, qubits: int) -> float:
    """The probability that a depolarising channel of average gate fidelity F leaves the state."""
    d = 2**qubits
    return min(1.0, max(0.0, (d * fidelity - 1) / (d - 1)))


def chip_noise(ops: list[tuple[str, float, tuple[int, ...]]], placement: tuple[int, ...],
               chip: Chip) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """(keep, p01 [k], p10 [k], reset error [k]) of native `ops` on `placement` from the calibration."""
    keep = 1.0
    for name, _, qs in ops:
        if name in ("CZ", "XY"):
            keep *= depolarising_keep(chip.gate_fidelity(qs[0], qs[1], name) or 1.0, 2)
        elif name == "RX":
            keep *= depolarising_keep(rx_fidelity(chip, qs[0]), 1)
    flip = np.array([1.0 - (chip.qubit_fidelity(q, "fRO") or 1.0) for q in placement])
    reset = np.array([1.0 - (chip.qubit_fidelity(q, "fAR") or 1.0) for q in placement])
    return keep, flip, flip.copy(), reset
