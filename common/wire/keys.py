"""Every Zenoh key expression of a run, in one place (docs/design.md, Wire protocol).

    qroute/<run>/weights               policy weights (latest version; also answered as a query)
    qroute/<run>/baseline              baseline-policy weights (same message type)
    qroute/<run>/rollouts/<actor>      rollout batches of one actor
    qroute/<run>/acks                  the learner's acknowledgements of rollout batches
    qroute/<run>/qpu/jobs              circuit jobs for the QPU gateway (query/reply)
    qroute/<run>/qpu/stats             the gateway's counters (query/reply, JSON)
    qroute/<run>/alive/<role>/<id>     liveliness tokens
"""

from __future__ import annotations

import re

from common.errors import ConfigError

ROOT = "qroute"
_CHUNK = re.compile(r"[A-Za-z0-9_\-][A-Za-z0-9_.\-]{0,63}")
ROLES = ("learner", "actor", "gateway")


def valid_chunk(value: object) -> bool:
    """Whether `value` is one plain key chunk: 1-64 letters, digits, '_', '.', '-', not starting
    with '.' (no '/', '*', '$', '?', '#', spaces or newlines; never a hidden or parent folder)."""
    return isinstance(value, str) and _CHUNK.fullmatch(value) is not None


def check_chunk(value: str, what: str) -> str:
    """A run id, actor id or client id, the same rule in every mode and in every message
    (they name key chunks and folders): ConfigError otherwise."""
    if not valid_chunk(value):
        raise ConfigError(f"{what} {value!r} must be 1-64 letters, digits, '_', '.', '-', not starting with '.'")
    return value


def weights(run: str) -> str:
    return f"{ROOT}/{check_chunk(run, 'run id')}/weights"


def baseline(run: str) -> str:
    return f"{ROOT}/{check_chunk(run, 'run id')}/baseline"


def acks(run: str) -> str:
    return f"{ROOT}/{check_chunk(run, 'run id')}/acks"


def rollouts(run: str, actor: str | None = None) -> str:
    """One actor's rollout key, or (actor None) the expression matching all actors."""
    tail = "*" if actor is None else check_chunk(actor, "actor id")
    return f"{ROOT}/{check_chunk(run, 'run id')}/rollouts/{tail}"


def qpu_jobs(run: str) -> str:
    return f"{ROOT}/{check_chunk(run, 'run id')}/qpu/jobs"


def qpu_stats(run: str) -> str:
    return f"{ROOT}/{check_chunk(run, 'run id')}/qpu/stats"


def alive(run: str, role: str, ident: str | None = None) -> str:
    """A role's liveliness token key, or (ident None) the expression matching all of that role."""
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r}")
    tail = "*" if ident is None else check_chunk(ident, f"{role} id")
    return f"{ROOT}/{check_chunk(run, 'run id')}/alive/{role}/{tail}"


def alive_all(run: str) -> str:
    """The expression matching every role's liveliness token of a run."""
    return f"{ROOT}/{check_chunk(run, 'run id')}/alive/**"


def last_chunk(key: str) -> str:
    return str(key).rsplit("/", 1)[-1]
