"""Where tensors live: CUDA when present, else the CPU, or what the user names."""

from __future__ import annotations

import torch

from viewimag.errors import UserError


def resolve_device(name: str, key: str = "device") -> torch.device:
    """``auto`` → CUDA when present, else CPU; otherwise the named device, checked (``key`` names the setting)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError as e:
        raise UserError(f"{key}={name}: {e}") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise UserError(f"{key}={name}: CUDA is not available on this machine")
    return device


def check_precision(precision: str, key: str = "precision") -> str:
    if precision not in ("fp32", "bf16"):
        raise UserError(f"{key}={precision}: expected fp32 or bf16")
    return precision


def autocast(device: torch.device, precision: str):
    """bf16 autocast for ``precision == "bf16"`` (CPUs with AMX and CUDA GPUs gain from it), else a no-op."""
    check_precision(precision)
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16")
