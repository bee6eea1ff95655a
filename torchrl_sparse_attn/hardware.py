"""What the machine offers: the CPU model, native bf16 matmul, and the update's precision.

``precision="bf16"`` runs the update's forward passes under ``torch.autocast`` with bfloat16
(float32 master weights, optimizer state, losses, targets and reward statistics). It pays off
only where bf16 matmul is native: on CPUs with AMX or AVX512-BF16 (Intel Sapphire Rapids and
later), and on CUDA devices that support bf16. Elsewhere bf16 is emulated, slower than float32,
and :func:`check_precision` refuses it.

Example:
    >>> check_precision("fp32", "cpu")
    >>> isinstance(cpu_model(), str)
    True
    >>> check_precision("fp16", "cpu")
    Traceback (most recent call last):
    ...
    ValueError: precision='fp16' is invalid: expected one of ['fp32', 'bf16']
"""

from __future__ import annotations

import contextlib
import functools
import platform
from typing import Any

import torch

__all__ = [
    "PRECISIONS",
    "autocast",
    "bf16_matmul_native",
    "check_precision",
    "cpu_flags",
    "cpu_model",
    "machine_line",
]

PRECISIONS = ("fp32", "bf16")
# CPU flags (as /proc/cpuinfo spells them) that give oneDNN a native bf16 matmul.
_BF16_FLAGS = ("amx_bf16", "avx512_bf16")


@functools.lru_cache(maxsize=1)
def _cpuinfo() -> dict[str, str]:
    try:
        with open("/proc/cpuinfo") as f:
            lines = f.read().splitlines()
    except OSError:
        return {}
    info: dict[str, str] = {}
    for line in lines:
        key, _, value = line.partition(":")
        info.setdefault(key.strip(), value.strip())
    return info


def cpu_model() -> str:
    """The CPU model name (``/proc/cpuinfo``) with its family and model numbers where it gives
    them (a virtual machine's name can be as bare as "AMD EPYC", the same for Zen 1 to Zen 5),
    or the platform's processor string."""
    info = _cpuinfo()
    name = info.get("model name") or platform.processor() or platform.machine()
    if "cpu family" in info and "model" in info:
        name += f" (family {info['cpu family']}, model {info['model']})"
    return name


def cpu_flags() -> frozenset[str]:
    """The CPU's feature flags (empty where ``/proc/cpuinfo`` is not readable)."""
    return frozenset(_cpuinfo().get("flags", "").split())


def bf16_matmul_native(device: Any = "cpu") -> bool:
    """Whether bf16 matmul runs natively on ``device`` (AMX / AVX512-BF16 CPUs, bf16 GPUs)."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if device.type == "cpu":
        return any(flag in cpu_flags() for flag in _BF16_FLAGS)
    return False


def machine_line(threads: int | None = None) -> str:
    """The CPU model, whether bf16 matmul is native, and the torch version, for benchmarks."""
    native = "native bf16 matmul" if bf16_matmul_native("cpu") else "no native bf16 matmul"
    flags = [f for f in _BF16_FLAGS if f in cpu_flags()]
    line = f"{cpu_model()} ({native}{': ' + ', '.join(flags) if flags else ''})"
    line += f", {torch.get_num_threads() if threads is None else threads} torch thread(s)"
    return line + f", torch {torch.__version__}"


def check_precision(precision: str, device: Any = "cpu") -> None:
    """Raises ``ValueError`` for an unknown precision, or bf16 where it is not native."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision={precision!r} is invalid: expected one of {list(PRECISIONS)}")
    if precision == "bf16" and not bf16_matmul_native(device):
        where = cpu_model() if torch.device(device).type == "cpu" else str(device)
        raise ValueError(
            f"precision='bf16' on {where}: bf16 matmul is not native there (no AMX or "
            "AVX512-BF16; bf16 would be emulated and slower than float32): use precision=fp32"
        )


def autocast(precision: str, device: Any = "cpu", *, cache_enabled: bool = True):
    """The context the update's forward passes run in: bf16 autocast, or nothing for fp32."""
    if precision == "fp32":
        return contextlib.nullcontext()
    check_precision(precision, device)
    return torch.autocast(
        torch.device(device).type, dtype=torch.bfloat16, cache_enabled=cache_enabled
    )
