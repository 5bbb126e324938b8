"""Run-time switches read from the environment (kept in one place)."""

from __future__ import annotations

import os

__all__ = ["quick_mode"]


def quick_mode() -> bool:
    """True when tests, notebooks and CI should use their small, fast settings.

    Set by ``KIPODE_QUICK=1``, and on by default under ``CI=true``; ``KIPODE_QUICK=0``
    turns it off even in CI.
    """
    flag = os.environ.get("KIPODE_QUICK")
    if flag is not None:
        return flag.strip().lower() not in ("", "0", "false", "no")
    return os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")
