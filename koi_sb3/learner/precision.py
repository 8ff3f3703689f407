"""Numerical precision of updates: fp32, or bf16 autocast where the hardware has native bf16.

bf16 keeps fp32's exponent range with an 8-bit mantissa, so autocast needs no loss scaling: the
forward passes' matrix products run in bf16, the weights, optimiser state, targets and losses
stay fp32. It pays where the hardware multiplies bf16 natively (CPUs with AVX512-BF16 or AMX,
CUDA GPUs of compute capability 8.0 and later); elsewhere it is emulated, correct but slower.

Example:
    >>> resolve_precision("fp32", "cpu")
    'fp32'
    >>> resolve_precision("auto", "cpu", cpu_flags=frozenset({"avx2"}))
    'fp32'
    >>> resolve_precision("auto", "cpu", cpu_flags=frozenset({"avx512_bf16"}))
    'bf16'
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Literal

import torch as th

from koi_sb3.choices import PRECISIONS, Precision

__all__ = ["PRECISIONS", "Precision", "autocast", "native_bf16", "read_cpu_flags", "resolve_precision",
           "resolve_torch_threads"]

# CPU flags (Linux /proc/cpuinfo names) of native bf16 matrix arithmetic.
BF16_CPU_FLAGS = frozenset({"avx512_bf16", "amx_bf16"})


def read_cpu_flags(cpuinfo: str | Path = "/proc/cpuinfo") -> frozenset[str]:
    """The CPU's feature flags from ``/proc/cpuinfo``; empty where there is no such file (macOS, Windows)."""
    try:
        text = Path(cpuinfo).read_text()
    except OSError:
        return frozenset()
    for line in text.splitlines():
        if line.startswith("flags"):
            return frozenset(line.partition(":")[2].split())
    return frozenset()


def native_bf16(device: th.device | str, cpu_flags: frozenset[str] | None = None) -> bool:
    """Whether ``device`` multiplies bf16 natively (CPU flags, or a CUDA capability of 8.0 or more)."""
    device = th.device(device)
    if device.type == "cuda":
        return th.cuda.is_available() and th.cuda.get_device_capability(device)[0] >= 8
    if device.type == "cpu":
        return bool((read_cpu_flags() if cpu_flags is None else cpu_flags) & BF16_CPU_FLAGS)
    return False


def resolve_precision(precision: str, device: th.device | str, cpu_flags: frozenset[str] | None = None
                      ) -> Literal["fp32", "bf16"]:
    """``fp32`` or ``bf16`` for a requested precision; ``auto`` is bf16 only where it is native."""
    if precision not in PRECISIONS:
        raise ValueError(f"unknown precision {precision!r}; choose one of {', '.join(PRECISIONS)}")
    if precision == "auto":
        return "bf16" if native_bf16(device, cpu_flags) else "fp32"
    return "bf16" if precision == "bf16" else "fp32"


@contextlib.contextmanager
def autocast(device: th.device, precision: str) -> Iterator[None]:
    """bf16 autocast on ``device`` when ``precision`` is ``"bf16"``, nothing otherwise."""
    if precision != "bf16":
        yield
        return
    with th.autocast(device_type=device.type, dtype=th.bfloat16):
        yield


def resolve_torch_threads(requested: int, pixels: bool) -> int | None:
    """The CPU threads torch should use, or None to leave torch's own setting alone.

    ``requested``: a count (>= 1) as given; 0 (auto): one for state observations, whose small
    networks lose more to a second thread's waits than they gain (4.6x slower beside a busy
    core: docs/results.md, "Torch threads"), and None (torch's default, a thread per core) for pixels.

    Example:
        >>> resolve_torch_threads(0, pixels=False), resolve_torch_threads(0, pixels=True)
        (1, None)
        >>> resolve_torch_threads(4, pixels=True)
        4
    """
    if requested < 0:
        raise ValueError(f"`torch_threads` must be >= 0 (0: auto) or None, got {requested}")
    if requested > 0:
        return requested
    return None if pixels else 1
