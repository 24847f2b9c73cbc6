"""What a batch of quantum-head jobs costs at the gateway, measured by a probe on the spot
(`launch.local --gateway` prints it before a run)."""

from __future__ import annotations

import logging
import time
from dataclasses import replace

from common.config import Config

log = logging.getLogger(__name__)


def gateway_cost(cfg: Config, layout: str, shots: int) -> str:
    """What the gateway's work per batch will be: its circuits (each instance's encoder, one job per
    layer, for the sampled routes and again for the baseline's), and the time the sampled backend
    takes for them here, from one such job run now on Aspen-8."""
    import torch

    from common.wire.messages import QpuJob
    from qpu_gateway.backends import make_backend
    from qpu_gateway.core import Gateway
    from qpu_gateway.jobs import circuit_count
    from qpu_gateway.topology import load_chip

    m, n = cfg.model, cfg.problem.num_customers + 1
    if m.quantum_heads == 0:
        return "QPU gateway: this model has no quantum encoder heads; the gateway will get no jobs"
    g = torch.Generator().manual_seed(0)

    def job(lay: str) -> QpuJob:
        return QpuJob("probe", lay, m.orientation, shots, 1e9, torch.rand(m.quantum_heads, n, 3, generator=g) * 6 - 3,
                      torch.rand(m.quantum_heads, n, 3, generator=g) * 6 - 3)

    jobs_per_batch = 2 * cfg.train.batch_size * m.encoder_layers
    per_batch = {lay: jobs_per_batch * circuit_count(job(lay)) for lay in (layout, "line6")}
    gw = Gateway(load_chip("aspen-8"), make_backend("sampled"))
    rate, ok = {}, True
    for lay in dict.fromkeys((layout, "line6")):
        probe = job(lay)
        for r in range(2):  # 8 jobs in one batch, as an actor sends them; the second round is timed
            t0 = time.perf_counter()
            pending = [gw.submit(replace(probe, job_id=f"probe-{lay}-{r}-{i}")) for i in range(8)]  # ids: no replays
            gw.process_pending()
        rate[lay] = 8 * circuit_count(probe) / max(time.perf_counter() - t0, 1e-6)
        ok = ok and all(p.reply is not None and p.reply.ok for p in pending)
    text = (f"QPU gateway: {layout}, {shots} shots: {per_batch[layout]:,} circuits per batch of {cfg.train.batch_size} "
            f"(sampled routes and baseline, {m.encoder_layers} layers x {m.quantum_heads} heads, {n} nodes), about "
            f"{per_batch[layout] / rate[layout]:.0f} s per batch with the sampled backend here "
            f"({rate[layout]:,.0f} circuits/s measured now{'' if ok else ', probe failed'})")
    if layout != "line6":
        text += (f"; the paper's line6 layout (--qpu-layout line6): {per_batch['line6']:,} circuits, about "
                 f"{per_batch['line6'] / rate['line6']:.0f} s")
    return text
