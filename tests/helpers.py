"""Helpers shared by the tests (one place, imported by the test modules)."""

from __future__ import annotations

import socket

import torch

BATCH_SHAPES = [(), (1,), (2, 3)]
FLOAT_DTYPES = [torch.float32, torch.float64]

# YCB-V's intrinsics: the default camera of kipode's synthetic data.
YCBV_K = torch.tensor(
    [[1066.778, 0.0, 312.9869], [0.0, 1067.487, 241.3109], [0.0, 0.0, 1.0]], dtype=torch.float64
)


def free_port() -> int:
    """A free TCP port on the loopback interface."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
