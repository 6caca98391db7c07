"""Where tensors live (CUDA when present, else the CPU, or what the user names), and in what precision."""

from __future__ import annotations

import functools
import os
import warnings
from pathlib import Path

import torch

from viewimag.errors import UserError


def resolve_device(name: str, key: str = "device") -> torch.device:
    """``auto`` → CUDA when present, else CPU; otherwise the named device, checked (``key`` names the setting).
    On CUDA, fp32 matmuls and convolutions may use TF32 tensor cores (Ampere and later)."""
    if name == "auto":
        device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    else:
        try:
            device = torch.device(name)
        except RuntimeError as e:
            raise UserError(f"{key}={name}: {e}") from None
        if device.type == "cuda" and not torch.cuda.is_available():
            raise UserError(f"{key}={name}: CUDA is not available on this machine")
    if device.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
    return device


PRECISIONS = ("auto", "fp32", "bf16")


@functools.cache
def _cpu_flags() -> frozenset[str]:
    """The CPU's feature flags (Linux); empty where /proc/cpuinfo is absent."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return frozenset()
    return frozenset(next((line.split(":", 1)[1].split() for line in lines if line.startswith("flags")), []))


def cpu_name() -> str:
    """The CPU's model name and its matrix/vector units (AMX, AVX512-BF16, AVX-512, AVX2), for benchmark
    tables: the first two are what ``precision=auto`` reads as bf16 hardware."""
    try:
        text = Path("/proc/cpuinfo").read_text()
        model = next(line.split(":", 1)[1].strip() for line in text.splitlines() if line.startswith("model name"))
    except (OSError, StopIteration):
        model = "unknown CPU"
    flags = _cpu_flags()
    units = [name for name, flag in (("AMX-BF16", "amx_bf16"), ("AVX512-BF16", "avx512_bf16"),
                                     ("AVX-512", "avx512f"), ("AVX2", "avx2")) if flag in flags]
    return f"{model} ({', '.join(units) or 'no AVX2'})"


def native_bf16(device: torch.device) -> bool:
    """Whether ``device`` computes bf16 in hardware: a CUDA GPU of compute capability 8.0 or later, or a CPU
    with AMX-BF16 or AVX512-BF16. Elsewhere bf16 is emulated, and slower than fp32."""
    if device.type == "cuda":  # bf16 tensor cores from Ampere (compute capability 8.0); V100 and T4 emulate it
        return torch.cuda.get_device_capability(device) >= (8, 0)
    return device.type == "cpu" and bool(_cpu_flags() & {"amx_bf16", "avx512_bf16"})


def check_precision(precision: str, key: str = "precision") -> str:
    if precision not in PRECISIONS:
        raise UserError(f"{key}={precision}: expected {', '.join(PRECISIONS)}")
    return precision


def resolve_precision(precision: str, device: torch.device, key: str = "precision") -> str:
    """``auto`` → bf16 where ``device`` computes it in hardware, else fp32; fp32 and bf16 as given (bf16 without
    hardware support with a warning)."""
    check_precision(precision, key)
    if precision == "bf16" and not native_bf16(device):
        warnings.warn(f"{key}=bf16: {device} has no bf16 units (AMX-BF16, AVX512-BF16 or a bf16 GPU), so bf16 is "
                      "emulated and much slower than fp32; precision=auto chooses for you", stacklevel=2)
    return "bf16" if _uses_bf16(precision, device) else "fp32"


def _uses_bf16(precision: str, device: torch.device) -> bool:
    return precision == "bf16" or (precision == "auto" and native_bf16(device))


def autocast(device: torch.device, precision: str):
    """bf16 autocast for ``precision`` bf16, or auto on a device with bf16 units; else a no-op."""
    check_precision(precision)
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=_uses_bf16(precision, device))


def cuda_rng_states() -> list[torch.Tensor]:
    """The RNG state of every visible CUDA device (none without CUDA), for a checkpoint."""
    return torch.cuda.get_rng_state_all() if torch.cuda.is_available() else []


def restore_cuda_rng(states: list[torch.Tensor]) -> None:
    """Restore the saved CUDA RNG states onto the devices visible now: a run saved with 4 visible GPUs
    may resume with 1 (a Ray trial) or none (a CPU); devices beyond the saved ones keep their state."""
    if not torch.cuda.is_available():
        return
    for i, state in enumerate(states[:torch.cuda.device_count()]):
        torch.cuda.set_rng_state(state, i)


def to_floats(metrics: dict[str, torch.Tensor | float]) -> dict[str, float]:
    """Scalar metrics as floats, with one device-to-host copy for all tensors (one sync on a GPU, not one each)."""
    keys = [k for k, v in metrics.items() if isinstance(v, torch.Tensor)]
    if not keys:
        return {k: float(v) for k, v in metrics.items()}
    values = torch.stack([metrics[k].detach().float().reshape(()) for k in keys]).tolist()
    return {k: float(v) for k, v in metrics.items() if k not in keys} | dict(zip(keys, values, strict=True))


# Where inductor keeps what it compiled, across processes and reboots (its default is under /tmp); the
# TORCHINDUCTOR_CACHE_DIR environment variable, where the user set it, wins (read before torch._dynamo, whose
# import sets it to inductor's default).
INDUCTOR_CACHE = Path.home() / ".cache" / "viewimag" / "inductor"
USER_INDUCTOR_CACHE = os.environ.get("TORCHINDUCTOR_CACHE_DIR")


def compiled(fn, what: str):
    """``fn`` under ``torch.compile``: the same maths, with fused kernels (on the CPU, C++ built by the
    system's compiler at the first call, for minutes; later processes reuse inductor's cache). Where
    compiling fails (no compiler, an operation dynamo cannot trace), it warns once and ``fn`` runs
    eagerly from then on."""
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = USER_INDUCTOR_CACHE or str(INDUCTOR_CACHE)
    import torch._dynamo  # heavy to import, and only needed here

    fast, failed = torch.compile(fn), False

    @functools.wraps(fn)
    def call(*args, **kwargs):
        nonlocal failed
        if not failed:
            try:
                return fast(*args, **kwargs)
            except torch._dynamo.exc.TorchDynamoException as e:  # the compiler's failure, not the input's
                failed = True
                cause = getattr(e, "inner_exception", None) or e  # the backend's own error, not dynamo's wrapper
                warnings.warn(f"torch.compile of {what} failed ({type(cause).__name__}: {str(cause).strip()[:300]}); "
                              "running it eagerly", stacklevel=2)
        return fn(*args, **kwargs)

    return call
