"""Readout calibration for mitigation: prepare all-|0> and all-|1> on every usable qubit, read out.

With symmetrised readout (X before measurement on half the shots) each qubit's error becomes a
symmetric flip with rate eps_q = (p01 + p10) / 2, which multiplies a parity of m qubits by
prod(1 - 2 eps_q); the correction divides it back (service.ReadoutCorrection).

The |1> preparation (RX(pi): two RX(pi/2) pulses) goes through the gates' noise too, so the
flips read after it overstate p10. Under gate-by-gate noise (`Noise(gates=True)`) the calibration
accounts for it: with k_q the product of the keeps of the pulses on qubit q (its native program),
the state read is k_q |1><1| + (1 - k_q) I/2, so P(read 0) = k_q p10 + (1 - k_q)(1 - p01 + p10)/2
and p10 = (P(read 0) - (1 - k_q)(1 - p01)/2) / ((1 + k_q)/2), p01 read after the empty |0>
preparation. The folded model and the QPU path keep the plain estimate (the published chip-study
figures were made with it).
"""

from __future__ import annotations

import logging
import math

from pyquil import Program
from pyquil.gates import RX

from qpu_gateway.backends import Backend, build_call
from qpu_gateway.density import gate_keep
from qpu_gateway.execution import ReadoutCorrection
from qpu_gateway.packing import pack
from qpu_gateway.topology import Chip

log = logging.getLogger(__name__)


def calibrate_readout(backend: Backend, chip: Chip, shots: int) -> ReadoutCorrection | None:
    if not backend.runs_circuits:
        return None
    backend.chip = chip
    edges = pack(chip, "factorized").placements
    account = bool(getattr(getattr(backend, "noise", None), "gates", False))
    wrong: dict[int, list[list[float]]] = {}  # per qubit: the flips read after |0>, after |1>
    keeps: dict[int, float] = {}  # per qubit: the |1> preparation's keep (gate-by-gate noise)
    for state in (0, 1):
        prog = Program()
        if state:
            prog += RX(3.141592653589793, 0)
            prog += RX(3.141592653589793, 1)
        call = build_call("factorized", [prog] * len(edges), edges, chip)
        for d, slot in zip(backend.run(call, shots), call.slots):
            for k, q in enumerate(slot.placement):
                flip = float(((d.bits[:, k] != state) * d.weights).sum())
                wrong.setdefault(q, [[], []])[state].append(flip)
                if state and account:
                    keeps[q] = math.prod(gate_keep(chip, name, qs) for name, _, qs in slot.native.ops if q in qs)
    eps = {}
    for q, (after0, after1) in wrong.items():
        p01, read0 = sum(after0) / len(after0), sum(after1) / len(after1)
        kq = keeps.get(q, 1.0)
        p10 = (read0 - (1 - kq) * (1 - p01) / 2) / ((1 + kq) / 2)
        eps[q] = (p01 + min(max(p10, 0.0), 1.0)) / 2
    log.info("readout calibration: mean flip rate %.4f over %d qubits", sum(eps.values()) / max(1, len(eps)),
             len(eps))
    return ReadoutCorrection(eps)
