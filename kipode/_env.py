"""Run-time switches read from the environment (kept in one place)."""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os
import sys

__all__ = ["quick_mode", "keep_freed_memory"]

# glibc's mallopt parameters (malloc.h): M_TRIM_THRESHOLD and M_MMAP_THRESHOLD.
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
#: Allocations up to this size stay on the heap (glibc's ceiling for the mmap threshold on 64 bits).
_MMAP_THRESHOLD = 32 * 1024 * 1024


def quick_mode() -> bool:
    """True when tests, notebooks and CI should use their small, fast settings.

    Set by ``KIPODE_QUICK=1``, and on by default under ``CI=true``; ``KIPODE_QUICK=0``
    turns it off even in CI.
    """
    flag = os.environ.get("KIPODE_QUICK")
    if flag is not None:
        return flag.strip().lower() not in ("", "0", "false", "no")
    return os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")


@functools.cache
def keep_freed_memory() -> bool:
    """Let this process keep and reuse the memory of freed tensors instead of returning it to the OS.

    glibc serves allocations above its mmap threshold (128 kB at first, adapting upwards) with
    fresh ``mmap`` pages and unmaps them when freed, so a training step that allocates the same
    megabyte-sized activations each time pays page faults and zero-filling for every one of them.
    Raising the mmap threshold to 32 MB and the trim threshold to 1 GB keeps those blocks on the
    heap for the next step. Done once per process; a no-op returning False where the C library is
    not glibc (macOS, Windows, musl).

    Returns:
        True when glibc accepted both settings.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD, 1 << 30))
