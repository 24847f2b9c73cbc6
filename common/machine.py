"""What machine a figure was measured on: CPU model, cores, the SIMD/matrix flags that decide
torch's speed, torch's version and thread count. Every benchmark prints this with its figures."""

from __future__ import annotations

import os
import platform
from pathlib import Path
from typing import Any

import torch

FLAGS = ("avx2", "fma", "avx512f", "avx512_bf16", "avx512_vnni", "amx_tile", "amx_bf16", "amx_int8")


def machine_info() -> dict[str, Any]:
    model, flags = platform.processor() or "unknown", set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and model in ("unknown", "", platform.processor()):
                model = line.split(":", 1)[1].strip()
            elif line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
                break
    except OSError:
        pass
    return {"cpu": model, "cores": os.cpu_count(), "flags": [f for f in FLAGS if f in flags],
            "torch": torch.__version__, "torch_threads": torch.get_num_threads()}


def describe() -> str:
    m = machine_info()
    return (f"{m['cpu']}, {m['cores']} cores, flags {' '.join(m['flags']) or 'none of ' + '/'.join(FLAGS[:3])}, "
            f"torch {m['torch']} ({m['torch_threads']} threads)")
