"""What this CPU is and which instruction sets it offers: float kernels (numpy, OpenBLAS, ONNX
Runtime's MLAS, torch) pick code paths by them, so float outputs agree to the last bit only between
machines with the same fingerprint."""

from __future__ import annotations

import os
import platform
import re
from pathlib import Path

CPU_FLAGS = {"avx2": "AVX2", "fma": "FMA", "f16c": "F16C", "avx512f": "AVX-512F", "avx512_vnni": "AVX-512 VNNI",
             "avx_vnni": "AVX-VNNI", "avx512_bf16": "AVX-512 BF16", "amx_tile": "AMX", "asimd": "NEON (asimd)",
             "asimddp": "NEON dot product"}
# Vector-unit flags that change which float kernels run (x86 and Arm names).
_SIMD_FLAG = re.compile(r"^(sse\w*|ssse3|avx\w*|fma\w*|f16c|amx\w*|asimd\w*|sve\w*|neon)$")


def _cpuinfo(cpuinfo: Path) -> tuple[str, set[str], bool]:
    model, flags = platform.processor() or platform.machine(), set()
    try:
        text = cpuinfo.read_text()
    except OSError:
        text = ""
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key in ("model name", "Model") and value.strip():
            model = value.strip()
        elif key in ("flags", "Features"):
            flags |= set(value.split())
    return model, flags, bool(text)


def cpu_info(cpuinfo: Path = Path("/proc/cpuinfo")) -> dict:
    model, flags, known = _cpuinfo(cpuinfo)
    return {"model": model, "machine": platform.machine(), "source": str(cpuinfo) if known else None,
            "flags": {label: (flag in flags) if known else None for flag, label in CPU_FLAGS.items()}}


def float_fingerprint(cpuinfo: Path = Path("/proc/cpuinfo")) -> dict:
    """The CPU model, its vector instruction sets and the OpenBLAS core override (set on some machines)."""
    model, flags, _ = _cpuinfo(cpuinfo)
    return {"cpu": model, "machine": platform.machine(), "simd": sorted(f for f in flags if _SIMD_FLAG.match(f)),
            "openblas_coretype": os.environ.get("OPENBLAS_CORETYPE")}


def saturates_u8s8_products(cpuinfo: Path = Path("/proc/cpuinfo")) -> bool:
    """True on x86 without VNNI: onnxruntime's uint8 x int8 kernels there multiply with VPMADDUBSW, which
    clips each pair of products at int16, so signed int8 weights give other sums than the model's
    (measured on a Zen 3: stream int8 drift 4.56 against 0.47 cm per 10 s with uint8 weights)."""
    _, flags, _ = _cpuinfo(cpuinfo)
    return "sse2" in flags and not flags & {"avx512_vnni", "avx_vnni"}  # every x86-64 lists sse2
