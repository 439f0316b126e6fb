"""The machine it runs on: device and numeric-precision selection (CUDA when present, bf16 autocast where it is
fast), what /proc says of the CPU and of this process's memory."""

from __future__ import annotations

import contextlib
from functools import lru_cache

import torch

from data.files.errors import UserError


class DeviceError(UserError, RuntimeError):
    """A device, precision or compile flag this machine cannot honour (a RuntimeError, as torch's own are)."""


def pick_device(name: str) -> torch.device:
    """``auto`` picks CUDA when present; asking for CUDA without one is an error."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise DeviceError("--device cuda was requested but no CUDA device is available")
    return torch.device(name)


@lru_cache(maxsize=1)
def cpu_info() -> str:
    """The text of /proc/cpuinfo (Linux); empty where there is none."""
    try:
        with open("/proc/cpuinfo") as f:
            return f.read()
    except OSError:
        return ""


def cpu_info_field(name: str) -> str | None:
    """The first CPU's ``name`` line of /proc/cpuinfo (``model name``, ``cpu MHz``), None if it has none."""
    for line in cpu_info().splitlines():
        if line.startswith(name):
            return line.split(":", 1)[1].strip()
    return None


def cpu_model() -> str:
    import platform

    return cpu_info_field("model name") or platform.processor() or "unknown"


def cpu_has_fast_bf16() -> bool:
    """AVX512-BF16 or AMX: bf16 matrix maths run natively (Linux /proc/cpuinfo flags)."""
    return any(f in cpu_info() for f in ("avx512_bf16", "amx_bf16"))


def resident_mib(peak: bool = False) -> float:
    """This process's resident memory, MiB: now (VmRSS) or its high-water mark (VmHWM), from /proc/self/status.

    The peak is not ``ru_maxrss`` where /proc has it: Linux carries that over exec from the forking parent, so a
    probe started by a benchmark process already holding 5 GB reports 5 GB whatever it does itself. Without /proc
    both fall back to ``ru_maxrss``.
    """
    key = "VmHWM:" if peak else "VmRSS:"
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def resolve_precision(precision: str, device: torch.device) -> str:
    """Turn ``auto`` into the fastest precision the hardware supports."""
    if precision != "auto":
        if precision == "fp16" and device.type == "cpu":
            raise DeviceError("--precision fp16 is for CUDA; use bf16 or fp32 on the CPU")
        return precision
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp16"
    return "bf16" if cpu_has_fast_bf16() else "fp32"


def bf16_is_emulated(precision: str, device: torch.device) -> bool:
    """A resolved bf16 on a CPU without native bf16 (AVX2 only), where oneDNN emulates it: an inference at 495
    took 7.2 s against 0.91 s in fp32 on an AVX2 EPYC."""
    return precision == "bf16" and device.type == "cpu" and not cpu_has_fast_bf16()


def emulated_bf16_warning(precision: str, device: torch.device) -> str | None:
    """The warning of training and evaluation for an emulated bf16 (``bf16_is_emulated``): they keep what was
    asked (a bf16 result can be reproduced); the live detector falls back to fp32 instead."""
    if bf16_is_emulated(precision, device):
        return ("warning: --precision bf16 on a CPU without native bf16 (AVX512-BF16/AMX) is emulated, several "
                "times slower than fp32 (--precision auto picks fp32 here)")
    return None


DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}


def autocast(precision: str, device: torch.device):
    """Autocast context for the resolved precision (a no-op for fp32)."""
    if precision == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=DTYPES[precision])


def memory_format(precision: str, device: torch.device) -> torch.memory_format:
    """channels_last lets oneDNN/cuDNN pick their fast bf16/fp16 convolution kernels."""
    return torch.channels_last if precision != "fp32" else torch.contiguous_format


def needs_grad_scaler(precision: str, device: torch.device) -> bool:
    return precision == "fp16" and device.type == "cuda"


def compiled_inference(model: torch.nn.Module, precision: str, device: torch.device):
    """Inference callable: BatchNorm folded, weights in ``precision``, channels_last, then ``torch.compile``.

    Inductor's ``freezing`` turns the weights into constants, so it prepacks them for oneDNN and
    fuses convolution + bias + ReLU / addition: measured here at input 256, one thread, a 2x shorter
    bf16 forward than the eager folded model. The first call compiles (tens of seconds on this CPU;
    inductor caches the result on disk). Input: (B, C, S, S) float32; output: a list of heatmaps, for a
    StackedHourglass the last stack's alone (``last_only``).
    """
    import torch._inductor.config as inductor_config

    from models.folding import fast_inference_model, fold_batchnorm, inference_kwargs
    from models.hourglass import StackedHourglass

    dtype = DTYPES[precision]
    if not isinstance(model, StackedHourglass):  # another network (the benchmark's peer): cast only
        import copy

        m = copy.deepcopy(model).to(dtype).to(memory_format=torch.channels_last)
    elif dtype == torch.float32:
        m = fold_batchnorm(model).to(memory_format=torch.channels_last)
    else:
        m = fast_inference_model(model, dtype)
    m = m.eval().to(device)
    compiled = torch.compile(m, dynamic=False)
    kw = inference_kwargs(model)

    compiled_once = []

    def run(x: torch.Tensor) -> list[torch.Tensor]:
        x = x.to(device, dtype, non_blocking=True).contiguous(memory_format=torch.channels_last)
        # freezing is read when a graph compiles: patch it for this model's calls only
        with torch.inference_mode(), inductor_config.patch(freezing=True):
            if compiled_once:
                return compiled(x, **kw)
            try:
                out = compiled(x, **kw)
            except Exception as e:  # inductor's errors (no C++ compiler, unsupported op) are many types
                raise DeviceError(f"--compile: torch.compile failed ({type(e).__name__}: {str(e)[:300]}); "
                                  f"on CPU it needs a C++ compiler (gcc or clang); run without --compile") from e
            compiled_once.append(True)
            return out

    return run
