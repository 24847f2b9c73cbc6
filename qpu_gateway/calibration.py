"""Readout calibration for mitigation: prepare all-|0> and all-|1> on every usable qubit, read out.

With symmetrised readout (X before measurement on half the shots) each qubit's error becomes a
symmetric flip with rate eps_q = (p01 + p10) / 2, which multiplies a parity of m qubits by
prod(1 - 2 eps_q); the correction divides it back (service.ReadoutCorrection).
"""

from __future__ import annotations

import logging

from pyquil import Program
from pyquil.gates import RX

from qpu_gateway.backends import Backend, build_call
from qpu_gateway.execution import ReadoutCorrection
from qpu_gateway.packing import pack
from qpu_gateway.topology import Chip

log = logging.getLogger(__name__)


def calibrate_readout(backend: Backend, chip: Chip, shots: int) -> ReadoutCorrection | None:
    if not backend.runs_circuits:
        return None
    backend.chip = chip
    edges = pack(chip, "factorized").placements
    flips: dict[int, list[float]] = {}
    for state in (0, 1):
        prog = Program()
        if state:
            prog += RX(3.141592653589793, 0)
            prog += RX(3.141592653589793, 1)
        call = build_call("factorized", [prog] * len(edges), edges, chip)
        for d, slot in zip(backend.run(call, shots), call.slots):
            for k, q in enumerate(slot.placement):
                wrong = float(((d.bits[:, k] != state) * d.weights).sum())
                flips.setdefault(q, []).append(wrong)
    eps = {q: sum(v) / len(v) for q, v in flips.items()}
    log.info("readout calibration: mean flip rate %.4f over %d qubits", sum(eps.values()) / max(1, len(eps)),
             len(eps))
    return ReadoutCorrection(eps)
