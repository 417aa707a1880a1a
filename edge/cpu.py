"""The CPU's instruction-set features that decide onnxruntime's INT8 kernel path.

- x86 with AVX512-VNNI or AVX-VNNI: u8 x s8 products accumulate in 32 bits (vpdpbusd), exact;
- x86 with AVX2 only: pairs of u8 x s8 products are summed into 16 bits with saturation
  (vpmaddubsw); weights within +-64 cannot overflow it, full-range int8 weights can;
- ARM with the dot-product extension (asimddp): 32-bit accumulation (udot/sdot), exact;
  plain NEON widens to 16/32 bits before it adds, exact.
"""
from __future__ import annotations

import platform
from pathlib import Path

#: the features named in reports, in this order
FEATURES = ("avx2", "avx512_vnni", "avx_vnni", "neon", "asimddp")


def cpu_flags(cpuinfo: str | Path = "/proc/cpuinfo") -> set[str]:
    """The flags (x86 'flags', ARM 'Features') of the first processor listed."""
    try:
        text = Path(cpuinfo).read_text()
    except OSError:
        return set()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip().lower() in ("flags", "features"):
            flags = set(value.split())
            if "asimd" in flags:
                flags.add("neon")
            return flags
    return set()


def int8_kernel_path(flags: set[str], machine: str | None = None) -> str:
    """Which onnxruntime u8s8 convolution kernel family this CPU takes, in words."""
    machine = (machine or platform.machine()).lower()
    if "avx512_vnni" in flags or "avx_vnni" in flags:
        return "x86 VNNI (32-bit accumulation, exact)"
    if "avx2" in flags:
        return "x86 AVX2 without VNNI (16-bit pair sums that saturate beyond +-64 weights)"
    if "asimddp" in flags:
        return "ARM dot product (32-bit accumulation, exact)"
    if "neon" in flags or machine in ("aarch64", "arm64"):
        return "ARM NEON (widening multiply, exact)"
    return f"{machine or 'unknown'}: generic kernels"


def describe(cpuinfo: str | Path = "/proc/cpuinfo") -> str:
    """One line: the machine, the features present of FEATURES, and the INT8 kernel path."""
    flags = cpu_flags(cpuinfo)
    present = [f for f in FEATURES if f in flags] or ["none of " + ", ".join(FEATURES)]
    return f"{platform.machine() or 'unknown'} {' '.join(present)}; INT8 path: {int8_kernel_path(flags)}"
