"""The process's random generators (torch's, numpy's legacy one, Python's ``random``): seed them
all at once, and save and restore their states (a resumed training run continues their streams)."""

from __future__ import annotations

import random

import numpy as np
import torch

__all__ = ["rng_state", "set_rng_state", "seed_everything"]


def rng_state() -> dict:
    """The states of torch's, numpy's legacy and Python's generators, as tensors and plain values
    (what ``torch.load(weights_only=True)`` reads back)."""
    np_state = np.random.get_state()  # noqa: NPY002 - the legacy global RNG, saved for resuming
    return {"torch": torch.get_rng_state(), "python": list(random.getstate()[1]),
            "python_version": random.getstate()[0], "python_gauss": random.getstate()[2],
            "numpy": torch.from_numpy(np.asarray(np_state[1]).astype(np.int64)),
            "numpy_pos": int(np_state[2]), "numpy_has_gauss": int(np_state[3]),
            "numpy_gauss": float(np_state[4])}


def set_rng_state(s: dict) -> None:
    """Set the three generators back to a state :func:`rng_state` recorded."""
    torch.set_rng_state(s["torch"])
    random.setstate((s["python_version"], tuple(s["python"]), s["python_gauss"]))
    np_state = ("MT19937", s["numpy"].numpy().astype(np.uint32), s["numpy_pos"], s["numpy_has_gauss"],
                s["numpy_gauss"])
    np.random.set_state(np_state)  # noqa: NPY002 - the legacy global RNG, restored for resuming


def seed_everything(seed: int) -> None:
    """Seed torch's, numpy's legacy and Python's generators with ``seed``."""
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 - code that still uses the global RNG
    torch.manual_seed(seed)
