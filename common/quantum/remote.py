"""A client for the QPU gateway: evaluate a layer's quantum heads on hardware (or a simulator).

    client = GatewayClient(session, run_id, layout="line6", shots=500)
    values, stderr, stats = client.evaluate(keys, queries)    # [H, n, 3] -> [H, n, n, 2]

Used by actors and `launch.eval` with `--qpu-gateway`: the policy's quantum heads then take their
expectation values from the gateway instead of the analytic path (inference only).
"""

from __future__ import annotations

import itertools
import os
from typing import Any

import torch
import zenoh

from common.errors import QrouteError
from common.wire import keys as wire_keys
from common.wire.messages import QpuJob, QpuReply, WireError


class GatewayError(QrouteError):
    """The gateway answered with an error, or did not answer in time."""


class GatewayClient:
    _ids = itertools.count()

    def __init__(self, session: zenoh.Session, run_id: str, layout: str = "line6", orientation: str = "QK",
                 shots: int = 500, deadline_ms: float = 60_000.0, timeout_s: float = 120.0) -> None:
        self.session = session
        self.key = wire_keys.qpu_jobs(run_id)
        self.layout, self.orientation, self.shots = layout, orientation, shots
        self.deadline_ms, self.timeout_s = deadline_ms, timeout_s
        self.history: list[dict[str, Any]] = []  # stats of every answered job

    def evaluate(self, key_angles: torch.Tensor, query_angles: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]]:
        return self.evaluate_many([(key_angles, query_angles)])[0]

    def evaluate_many(self, jobs: list[tuple[torch.Tensor, torch.Tensor]]
                      ) -> list[tuple[torch.Tensor, torch.Tensor, dict[str, Any]]]:
        """Send every job at once (so the gateway can pack them into shared calls), then collect."""
        handles = []
        for key_angles, query_angles in jobs:
            job_id = f"{os.getpid()}-{next(self._ids)}"
            job = QpuJob(job_id, self.layout, self.orientation, self.shots, self.deadline_ms,
                         key_angles.detach().double().cpu(), query_angles.detach().double().cpu())
            handles.append((job_id, self.session.get(self.key, payload=job.encode(), timeout=self.timeout_s)))
        return [self._collect(job_id, h) for job_id, h in handles]

    def _collect(self, job_id: str, handle: Any) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]]:
        for r in handle:
            if r.ok is None:
                continue
            try:
                rep = QpuReply.decode(r.ok.payload.to_bytes())
            except WireError as exc:
                raise GatewayError(f"unreadable gateway reply: {exc}") from None
            if rep.job_id != job_id:
                continue
            if not rep.ok or rep.values is None or rep.stderr is None:
                raise GatewayError(f"gateway: {rep.error}")
            self.history.append({**(rep.stats or {}), "backend": rep.backend})
            return rep.values, rep.stderr, rep.stats or {}
        raise GatewayError(f"no answer from a QPU gateway on {self.key} within {self.timeout_s:.0f} s")


def attach_gateway(policy: torch.nn.Module, client: GatewayClient | None) -> int:
    """Route every quantum head of `policy` through `client` (None: back to the analytic path).
    Each layer sends one job per instance of the batch, all at once. Returns the heads attached."""
    from common.model.attention import QuantumCompat

    n = 0
    for m in policy.modules():
        if isinstance(m, QuantumCompat):
            if client is None:
                m.expectations = None
            else:
                def run(key: torch.Tensor, query: torch.Tensor, c: GatewayClient = client) -> torch.Tensor:
                    out = c.evaluate_many([(key[b], query[b]) for b in range(key.shape[0])])
                    return torch.stack([v for v, _, _ in out])
                m.expectations = run
            n += 1
    return n


def add_qpu_args(ap: Any) -> None:
    g = ap.add_argument_group("hardware-in-the-loop (QPU gateway)")
    g.add_argument("--qpu-gateway", default=None, metavar="RUN_ID",
                   help="evaluate the quantum heads on the QPU gateway serving this run id")
    g.add_argument("--qpu-layout", default="line6", choices=("line6", "4q", "factorized"))
    g.add_argument("--qpu-shots", type=int, default=500)
