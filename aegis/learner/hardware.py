"""What the device does fast, for the settings that default to 'auto'.

bf16 pays only where the matmuls run in it natively: AMX or AVX512-BF16 on a CPU (about 8
times fp32 on 2 threads of one such machine), a CUDA device that supports it. Elsewhere torch
emulates it: on an AVX2-only CPU a 512 x 256 x 256 bf16 matmul took 114 ms against fp32's 2.2.
"""

from __future__ import annotations

import functools
from pathlib import Path

import torch

NATIVE_BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")


@functools.cache
def cpu_flags(cpuinfo: str = "/proc/cpuinfo") -> frozenset[str]:
    """The CPU's feature flags (Linux); empty where /proc/cpuinfo cannot be read."""
    try:
        text = Path(cpuinfo).read_text()
    except OSError:
        return frozenset()
    for line in text.splitlines():
        if line.startswith("flags"):
            return frozenset(line.split(":", 1)[1].split())
    return frozenset()


def native_bf16(device: torch.device, flags: frozenset[str] | None = None) -> tuple[bool, str]:
    """Whether `device` runs bf16 matmuls natively, and what says so."""
    if device.type == "cuda":
        ok = torch.cuda.is_bf16_supported()
        return ok, f"CUDA device {'supports' if ok else 'lacks'} bf16"
    if device.type == "cpu":
        flags = cpu_flags() if flags is None else flags
        found = [f for f in NATIVE_BF16_CPU_FLAGS if f in flags]
        if found:
            return True, f"the CPU has {found[0]}"
        return False, f"the CPU has neither {' nor '.join(NATIVE_BF16_CPU_FLAGS)} (bf16 would be emulated)"
    return False, f"no bf16 rule for device type '{device.type}'"


def resolve_precision(setting: str, device: torch.device, flags: frozenset[str] | None = None) -> tuple[str, str]:
    """('fp32' or 'bf16', why) for a config's precision: 'auto' takes bf16 where it is native;
    an explicit setting is kept, with the reason saying when bf16 will be slow."""
    native, why = native_bf16(device, flags)
    if setting == "auto":
        return ("bf16" if native else "fp32"), f"precision = 'auto': {'bf16' if native else 'fp32'}, {why}"
    if setting == "bf16" and not native:
        return "bf16", f"precision = 'bf16' although {why}: expect it to be many times slower than fp32"
    return setting, f"precision = '{setting}'"
