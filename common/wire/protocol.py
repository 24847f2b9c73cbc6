"""The names every role shares, in one place: change a contract here and nowhere else.

- QPU layouts and their qubit widths, and the CNOT orientations of the quantum heads' circuits
  (the circuits themselves are in common/quantum/, the physics of each orientation in paulis.py);
- the message types of common/wire/messages.py;
- the seed-stream tags: the data of a stream is `stream_seed(seed, TAG, ...)` (common/vrp), so a
  run, its resume and its actors draw the same instances; the values are part of every run's
  reproducibility and must never change;
- the acknowledgement key of an actor incarnation ("a0:123") that the learner and actors share.
(The key expressions are in common/wire/keys.py.)
"""

from __future__ import annotations

from enum import IntEnum

LAYOUT_WIDTH: dict[str, int] = {"4q": 4, "line6": 6, "factorized": 2}
"""Qubits one circuit of each layout occupies: `4q` the paper's 4-qubit pair circuit (it needs a
4-cycle), `line6` its SWAP-free 6-qubit line, `factorized` one 2-qubit state per node and role."""
LAYOUTS: tuple[str, ...] = tuple(LAYOUT_WIDTH)

ORIENTATIONS: tuple[str, ...] = ("QK", "KK", "KQ", "QQ")
"""Which qubit of each pair controls the CNOTs: the first letter for (1, 3), the second for (2, 4)."""

MESSAGE_TYPES: tuple[str, ...] = ("weights", "acks", "rollout", "qpu_job", "qpu_reply")


class Stream(IntEnum):
    """Seed-stream tags (values fixed forever: they decide every run's data)."""

    DATA = 0  # training batches: (epoch, batch) in serial mode
    VAL = 1  # the trainer's fixed validation set
    HELD = 2  # the t-test baseline's held sets, drawn afresh after each update
    INIT = 3  # model initialisation
    CALIB = 4  # the batch-norm calibration batch
    BASELINE_SAMPLE = 5  # the numbers a batch's sampled baseline episodes are drawn from: (data seed)
    STARTS = 6  # the multistart baseline's first customers of a batch: (data seed)
    ACTOR_DATA = 10  # an actor's batches: (actor, incarnation, seq)
    ACTOR_SAMPLE = 11  # an actor's sampling generator
    ACTOR_BASELINE_SAMPLE = 12  # retired: actors draw baseline episodes from BASELINE_SAMPLE (checkable)
    TEST = 77  # experiments/quality.py's test instances
    IMITATION = 78  # experiments/imitation_study.py's teacher instances
    EVAL = 99  # launch.eval's random instances of a preset
    COMPARE_VAL = 101  # experiments.compare_heads' and experiments.haul_study's common validation set


def ack_key(actor: str, incarnation: int) -> str:
    """The key of an actor incarnation in acknowledgements and counters ("a0:123")."""
    return f"{actor}:{incarnation}"
