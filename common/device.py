"""Where and in what precision the model runs: `train.device` and `train.precision`.

    resolve_device("auto")          -> cuda when present, else mps when present, else cpu
    resolve_device("cuda:1")        -> ConfigError unless that GPU exists
    autocast_dtype("auto", device)  -> torch.bfloat16 where bf16 pays on this machine, else None
    resolve_precision("auto", device) -> "bf16" or "fp32": what a run records and its actors use

`bf16` autocasts the encoder's and decoder's matmuls (common/model/policy.py); costs, masks, the
logits' softmax, log-likelihood sums, the encoder's CPU attention kernel and the optimizer stay
fp32. `auto` decides once per process with a probe: on a GPU, bf16 when the GPU supports it; on a
CPU, bf16 when a bf16 GEMM of the encoder's shape runs at least `PROBE_GAIN` times faster than an
fp32 one (CPUs with AMX or AVX512-BF16; experiments/precision.py measures what it gives).
"""

from __future__ import annotations

import functools
import logging
import time

import torch

from common.errors import ConfigError

log = logging.getLogger(__name__)

DEVICES = ("cpu", "cuda", "mps", "auto")  # and cuda:N
PRECISIONS = ("fp32", "bf16", "auto")
PROBE_GAIN = 2.0


def valid_device(spec: str) -> bool:
    """Whether `spec` names a device kind this project knows (not whether it is present)."""
    if spec in DEVICES:
        return True
    kind, _, index = spec.partition(":")
    return kind == "cuda" and index.isdigit()


def resolve_device(spec: str) -> torch.device:
    """The torch device of `train.device`; ConfigError (one line, exit 2) when it is not here."""
    if not valid_device(spec):
        raise ConfigError(f"train.device must be cpu, cuda, cuda:N, mps or auto, got {spec!r}")
    if spec == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda")
        if torch.backends.mps.is_available():
            return torch.device("mps")
        return torch.device("cpu")
    dev = torch.device(spec)
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"train.device={spec}: no CUDA device here (torch {torch.__version__}, "
                              f"built {'with' if torch.backends.cuda.is_built() else 'without'} CUDA)")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ConfigError(f"train.device={spec}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    if dev.type == "mps" and not torch.backends.mps.is_available():
        raise ConfigError(f"train.device={spec}: MPS is not available here")
    return dev


def autocast_dtype(precision: str, device: torch.device) -> torch.dtype | None:
    """torch.bfloat16 when the model should autocast to bf16, None for fp32."""
    if precision not in PRECISIONS:
        raise ConfigError(f"train.precision must be fp32, bf16 or auto, got {precision!r}")
    if precision == "fp32":
        return None
    if precision == "bf16":
        return torch.bfloat16
    return torch.bfloat16 if bf16_pays(device.type) else None


def resolve_precision(precision: str, device: torch.device) -> str:
    """`fp32` or `bf16`: the precision a run trains in. The learner resolves `auto` once, before
    its model exists, so that its config.toml, checkpoints, weights messages (its actors' precision)
    and model card say what was used, and a resume keeps it."""
    return "bf16" if autocast_dtype(precision, device) is torch.bfloat16 else "fp32"


@functools.cache
def bf16_pays(device_type: str) -> bool:
    """The `auto` probe, once per process and device type (logged)."""
    if device_type == "cuda":
        ok = torch.cuda.is_bf16_supported()
        log.info("precision auto: %s (CUDA bf16 %s)", "bf16" if ok else "fp32", "supported" if ok else "unsupported")
        return ok
    if device_type != "cpu":
        return False
    gain = bf16_gemm_gain()
    ok = gain >= PROBE_GAIN
    log.info("precision auto: %s (a bf16 GEMM runs %.2fx an fp32 one here)", "bf16" if ok else "fp32", gain)
    return ok


def bf16_gemm_gain(rows: int = 4096, k: int = 128, cols: int = 512, reps: int = 5) -> float:
    """fp32 time / bf16 time of a [rows, k] x [k, cols] GEMM (the encoder's feed-forward shape)."""
    g = torch.Generator().manual_seed(0)
    a, w = torch.randn(rows, k, generator=g), torch.randn(k, cols, generator=g)

    def best(x: torch.Tensor, y: torch.Tensor) -> float:
        x @ y  # warm-up (oneDNN picks its kernel)
        times = []
        for _ in range(reps):
            t0 = time.perf_counter()
            x @ y
            times.append(time.perf_counter() - t0)
        return min(times)

    return best(a, w) / max(best(a.bfloat16(), w.bfloat16()), 1e-9)
