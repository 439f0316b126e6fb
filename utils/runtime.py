"""Device and numeric-precision selection: CUDA when present, bf16 autocast where it is fast."""

from __future__ import annotations

import contextlib
from functools import lru_cache

import torch


def pick_device(name: str) -> torch.device:
    """``auto`` picks CUDA when present; asking for CUDA without one is an error."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("--device cuda was requested but no CUDA device is available")
    return torch.device(name)


@lru_cache(maxsize=1)
def cpu_has_fast_bf16() -> bool:
    """AVX512-BF16 or AMX: bf16 matrix maths run natively (Linux /proc/cpuinfo flags)."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = f.read()
    except OSError:
        return False
    return any(f in flags for f in ("avx512_bf16", "amx_bf16"))


def resolve_precision(precision: str, device: torch.device) -> str:
    """Turn ``auto`` into the fastest precision the hardware supports."""
    if precision != "auto":
        if precision == "fp16" and device.type == "cpu":
            raise RuntimeError("--precision fp16 is for CUDA; use bf16 or fp32 on the CPU")
        return precision
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp16"
    return "bf16" if cpu_has_fast_bf16() else "fp32"


def autocast(precision: str, device: torch.device):
    """Autocast context for the resolved precision (a no-op for fp32)."""
    if precision == "fp32":
        return contextlib.nullcontext()
    dtype = torch.bfloat16 if precision == "bf16" else torch.float16
    return torch.autocast(device_type=device.type, dtype=dtype)


def memory_format(precision: str, device: torch.device) -> torch.memory_format:
    """channels_last lets oneDNN/cuDNN pick their fast bf16/fp16 convolution kernels."""
    return torch.channels_last if precision != "fp32" else torch.contiguous_format


def needs_grad_scaler(precision: str, device: torch.device) -> bool:
    return precision == "fp16" and device.type == "cuda"
