"""A policy's quantum heads answered by a QPU gateway in this process, over loopback Zenoh: the
real client and server code paths (common/quantum/remote.py, qpu_gateway/service.py) without a
separate process, for the studies that decode through a gateway (qpu_study, hardware_episode)."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from common.quantum.remote import GatewayClient, JobOptions, attach_gateway
from common.wire.session import free_port, open_session


@contextmanager
def gateway_attached(policy: Any, chip: Any, backend: Any, options: Any, job: JobOptions, correction: Any = None,
                     name: str = "study") -> Iterator[tuple[Any, GatewayClient]]:
    """(gateway, client) while `policy`'s quantum heads send every expectation to a Gateway of
    `chip` and `backend` (qpu_gateway.core GatewayOptions `options`, readout `correction`) served
    on a free loopback port; on exit the heads are exact again and the gateway stopped."""
    from qpu_gateway.core import Gateway
    from qpu_gateway.service import GatewayServer

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    gw = Gateway(chip, backend, options, correction)
    with open_session(listen=[endpoint]) as gs, open_session(connect=[endpoint]) as cs:
        worker = threading.Thread(target=GatewayServer(gw).serve, args=(gs, name), daemon=True)
        worker.start()
        time.sleep(0.2)
        client = GatewayClient(cs, name, job)
        attach_gateway(policy, client)
        try:
            yield gw, client
        finally:
            attach_gateway(policy, None)
            gw.stop.set()
            worker.join(30)
