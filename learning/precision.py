"""Which precision the learner's matmuls use: bf16 compute copies only where the CPU computes bf16 natively.

bf16 pays off only with hardware bf16 (AVX-512 BF16 or AMX tiles): there a 640x512x512 matmul ran ~6x faster
than fp32. Without it (an AVX2-only CPU, e.g. the AMD EPYC VMs seen here) torch emulates bf16 and the same
matmul ran ~60x SLOWER than fp32 (1.2 vs 76 GFLOP/s on one core). So "auto" -- the default wherever a
precision is chosen -- means bf16 if and only if `native_bf16()`.
"""

from __future__ import annotations

import torch

from retarget.errors import ConfigError

PRECISIONS = ("auto", "bf16", "fp32")


def native_bf16() -> bool:
    """Whether this CPU has hardware bf16 matmuls (AVX-512 BF16 or AMX tiles)."""
    cpu = torch.cpu
    return bool(cpu._is_avx512_bf16_supported() or cpu._is_amx_tile_supported())


def resolve_bf16(precision: str) -> bool:
    """ "auto" | "bf16" | "fp32" -> whether to use bf16 compute copies (`LearnerConfig.bf16`)."""
    if precision not in PRECISIONS:
        raise ConfigError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    return native_bf16() if precision == "auto" else precision == "bf16"


def cpu_capability() -> str:
    """torch's name of the CPU's vector ISA ("AVX512", "AVX2", ...), for benchmark reports."""
    return str(torch.backends.cpu.get_cpu_capability())


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo; the platform's processor string elsewhere), for reports."""
    import platform

    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"
