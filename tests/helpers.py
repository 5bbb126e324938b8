"""Helpers shared by the tests (one place, imported by the test modules).

- Parametrisations: ``BATCH_SHAPES`` and ``FLOAT_DTYPES`` (STYLE.md, item 12).
- Cameras and ports: ``YCBV_K`` (the default camera of kipode's synthetic data), ``free_port``.
- Scenes with known answers for the likelihood, distribution and SO(3) tests (kept small,
  r = 64): ``R_CROP``, ``K_CROP``, ``T_OBJ``, ``GEN``, ``object_keypoints``,
  ``gaussian_log_heatmaps``, ``pose_log_heatmaps``, ``smooth_random_log_heatmaps``.
- ``one_thread``: an autouse fixture, active only in the test modules that import it by name.

The browser tests' JupyterLab/Chromium driver is not here: it is ``tests/browser_utils.py``,
used by ``tests/test_browser.py`` alone.
"""

from __future__ import annotations

import socket

import pytest
import torch

from kipode.camera import project, transform_points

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


# ----------------------------------------------------------------------------- known scenes

R_CROP = 64
# A 64 px crop of an object ~10 cm across at 0.5 m.
K_CROP = torch.tensor([[250.0, 0.0, 31.5], [0.0, 250.0, 31.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
T_OBJ = torch.tensor([0.0, 0.0, 0.5], dtype=torch.float64)


def GEN(seed: int) -> torch.Generator:
    """A CPU generator seeded with ``seed`` (the tests' one way to make seeded randomness)."""
    return torch.Generator().manual_seed(seed)


def object_keypoints(n: int = 16, seed: int = 0, radius: float = 0.045) -> torch.Tensor:
    """``n`` keypoints of an ellipsoidal object, the farthest at ``radius`` metres (all inside the crop)."""
    g = torch.Generator().manual_seed(seed)
    kp = torch.randn(n, 3, generator=g, dtype=torch.float64) * torch.tensor([0.05, 0.035, 0.025],
                                                                            dtype=torch.float64)
    return kp * (radius / kp.norm(dim=-1).max())


def gaussian_log_heatmaps(uv: torch.Tensor, sigma: float, r: int = R_CROP) -> torch.Tensor:
    """Log-softmax heatmaps ``(N, r, r)``: an isotropic Gaussian of ``sigma`` px at each ``uv (N, 2)``.

    ``uv`` may also be ``(N, k, 2)``: an equal mixture of ``k`` Gaussians per channel.
    """
    if uv.dim() == 2:
        uv = uv[:, None]
    ar = torch.arange(r, dtype=torch.float64)
    yy, xx = torch.meshgrid(ar, ar, indexing="ij")
    d2 = (xx - uv[..., 0, None, None]) ** 2 + (yy - uv[..., 1, None, None]) ** 2  # (N, k, r, r)
    logits = torch.logsumexp(-d2 / (2 * sigma**2), 1)
    return torch.log_softmax(logits.flatten(1), -1).view(-1, r, r)


def pose_log_heatmaps(R: torch.Tensor, keypoints: torch.Tensor, sigma: float, t: torch.Tensor = T_OBJ,
                      K: torch.Tensor = K_CROP) -> torch.Tensor:
    """The heatmaps of a perfect network for the pose ``(R, t)``."""
    return gaussian_log_heatmaps(project(transform_points(R, t, keypoints), K), sigma)


def smooth_random_log_heatmaps(n: int, r: int = R_CROP, seed: int = 0, dtype=torch.float64) -> torch.Tensor:
    """Random but smooth log-softmax heatmaps (blurred noise plus a broad bump)."""
    g = torch.Generator().manual_seed(seed)
    noise = torch.randn(n, 1, r, r, generator=g, dtype=torch.float64)
    k = torch.ones(1, 1, 5, 5, dtype=torch.float64) / 25
    logits = 3 * torch.nn.functional.conv2d(noise, k, padding=2)[:, 0]
    return torch.log_softmax(logits.flatten(1), -1).view(n, r, r).to(dtype)


@pytest.fixture(autouse=True)
def one_thread():
    """Run a test on one intra-op thread, then restore the setting.

    The engine's eager kernels are many small parallel ops; on a shared, overloaded 2-core
    machine two OpenMP threads made them up to 25 x slower than one (the results are the same).
    Autouse only where imported: ``from tests.helpers import one_thread  # noqa: F401``.
    """
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
