"""Run-time switches read from the environment (kept in one place)."""

from __future__ import annotations

import os

__all__ = ["quick_mode", "cpu_info", "cpu_has_native_bf16"]


def quick_mode() -> bool:
    """True when tests, notebooks and CI should use their small, fast settings.

    Set by ``KIPODE_QUICK=1``, and on by default under ``CI=true``; ``KIPODE_QUICK=0``
    turns it off even in CI.
    """
    flag = os.environ.get("KIPODE_QUICK")
    if flag is not None:
        return flag.strip().lower() not in ("", "0", "false", "no")
    return os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")


#: The CPU flags of native bfloat16 arithmetic (x86: AVX512-BF16, AMX-BF16; Arm: the BF16 extension).
BF16_FLAGS = ("avx512_bf16", "amx_bf16", "bf16")


def cpu_info(cpuinfo: str = "/proc/cpuinfo") -> tuple[str, set[str]] | None:
    """``(model name, instruction-set flags)`` of this CPU from ``cpuinfo`` (x86 ``flags``, Arm
    ``Features``); ``None`` when the file cannot be read (not Linux)."""
    try:
        with open(cpuinfo, encoding="utf-8") as f:
            text = f.read()
    except OSError:
        return None
    model, flags = "", set()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip().lower()
        if key == "model name" and not model:
            model = value.strip()
        elif key in ("flags", "features"):
            flags.update(value.split())
    return model, flags


def cpu_has_native_bf16(cpuinfo: str = "/proc/cpuinfo") -> bool | None:
    """Whether this CPU computes in bfloat16 natively, from the flags of ``cpuinfo``; ``None`` when
    the file cannot be read (not Linux). Without it, bfloat16 autocast is emulated: a training step
    runs many times slower than in float32 (about 20x on 2 cores of an AMD EPYC with AVX2 only)."""
    info = cpu_info(cpuinfo)
    return None if info is None else any(flag in info[1] for flag in BF16_FLAGS)
