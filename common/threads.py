"""Per-process thread budgets so that several roles on one machine do not oversubscribe the cores."""

from __future__ import annotations

import os

import torch

from common.errors import ConfigError


def set_threads(n: int | None = None) -> int:
    """Set torch's intra-op threads (default: all cores) and one inter-op thread; return the count."""
    cores = os.cpu_count() or 1
    if n is not None and n < 0:
        raise ConfigError(f"--threads must be >= 0 (0: all cores), got {n}")
    n = cores if n is None or n == 0 else min(n, cores)
    torch.set_num_threads(n)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # already set once in this process
        pass
    return n
