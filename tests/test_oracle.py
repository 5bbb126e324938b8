"""Tests of kipode.oracle: the ideal network's heatmaps, plain and symmetric."""

import math

import pytest
import torch

from kipode import ShapeError
from kipode.data.crops import gaussian_heatmaps
from kipode.oracle import oracle_log_heatmaps, symmetric_oracle_log_heatmaps, symmetry_mixtures
from tests.helpers import BATCH_SHAPES, FLOAT_DTYPES


@pytest.mark.parametrize("batch", BATCH_SHAPES)
@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_oracle_heatmaps_are_normalised_gaussians(batch, dtype):
    g = torch.Generator().manual_seed(1)
    kp = torch.rand(*batch, 4, 2, generator=g, dtype=dtype) * 6 + 5
    h = oracle_log_heatmaps(kp, size=16, sigma=1.5)
    assert h.shape == (*batch, 4, 16, 16) and h.dtype == dtype
    assert torch.isfinite(h).all()
    torch.testing.assert_close(h.exp().sum((-1, -2)), torch.ones(*batch, 4, dtype=dtype))
    # the mean of the heatmap is the keypoint (it lies well inside the crop)
    p = h.exp()
    px = torch.arange(16, dtype=dtype)
    u = (p.sum(-2) * px).sum(-1)
    v = (p.sum(-1) * px).sum(-1)
    torch.testing.assert_close(torch.stack([u, v], -1), kp, atol=0.02, rtol=0)
    # log-ratio between two pixels is the Gaussian's exponent
    k0 = kp.reshape(-1, 4, 2)[0, 0]
    d0 = (0 - k0[0]) ** 2 + (0 - k0[1]) ** 2
    d1 = (5 - k0[0]) ** 2 + (3 - k0[1]) ** 2
    hf = h.reshape(-1, 4, 16, 16)[0, 0]
    assert math.isclose(float(hf[3, 5] - hf[0, 0]), float((d0 - d1) / (2 * 1.5**2)), rel_tol=1e-4)


def test_oracle_heatmaps_reject_bad_input():
    with pytest.raises(ShapeError, match="keypoints_2d"):
        oracle_log_heatmaps(torch.zeros(4, 3), size=8)
    with pytest.raises(ValueError, match="size"):
        oracle_log_heatmaps(torch.zeros(4, 2), size=0)
    with pytest.raises(ValueError, match="sigma"):
        oracle_log_heatmaps(torch.zeros(4, 2), size=8, sigma=0.0)
    with pytest.raises(ValueError, match="finite"):
        oracle_log_heatmaps(torch.full((4, 2), float("nan")), size=8)


_K_SYM = torch.tensor([[200.0, 0, 31.5], [0, 200.0, 31.5], [0, 0, 1]], dtype=torch.float64)


def _turns_about_z(n):
    from kipode.so3 import rotvec_to_rotmat

    phi = torch.arange(n, dtype=torch.float64) * (2 * math.pi / n)
    return rotvec_to_rotmat(torch.stack([0 * phi, 0 * phi, phi], -1))  # (n, 3, 3), identity first


def test_symmetric_oracle_with_the_identity_is_the_plain_oracle():
    from kipode.camera import project, transform_points
    from kipode.so3 import random_rotations

    g = torch.Generator().manual_seed(3)
    kp = (torch.rand(5, 3, generator=g, dtype=torch.float64) - 0.5) * 0.05
    R = random_rotations(1, generator=g, dtype=torch.float64)[0]
    t = torch.tensor([0.0, 0.0, 0.5], dtype=torch.float64)
    identity = torch.eye(3, dtype=torch.float64)[None]
    h = symmetric_oracle_log_heatmaps(kp, R, t, _K_SYM, identity, size=64, sigma=1.5)
    plain = oracle_log_heatmaps(project(transform_points(R, t, kp), _K_SYM), 64, 1.5)
    torch.testing.assert_close(h, plain)
    # a keypoint on the symmetry axis is fixed by every turn: its heatmap stays one Gaussian, for an
    # axis through any point c (here c = kp[0], axis parallel to z)
    h_turns = symmetric_oracle_log_heatmaps(kp, R, t, _K_SYM, _turns_about_z(8), size=64, sigma=1.5,
                                            centre=kp[0])
    torch.testing.assert_close(h_turns[0], plain[0])
    assert not torch.allclose(h_turns[1], plain[1])


def test_symmetric_oracle_splits_a_half_turn_into_two_peaks_and_a_turn_into_a_ring():
    t = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    kp = torch.tensor([[0.05, 0.0, 0.0]], dtype=torch.float64)  # 10 px right of the axis at this depth
    eye = torch.eye(3, dtype=torch.float64)
    h2 = symmetric_oracle_log_heatmaps(kp, eye, t, _K_SYM, _turns_about_z(2), size=64, sigma=1.0)[0].exp()
    torch.testing.assert_close(h2.sum(), torch.tensor(1.0, dtype=torch.float64))
    left, right = h2[:, :32].sum(), h2[:, 32:].sum()  # peaks at u = 41.5 and u = 21.5
    assert abs(float(left) - 0.5) < 1e-6 and abs(float(right) - 0.5) < 1e-6
    # the camera looks down the axis, so the turns trace a circle of 10 px around the crop's centre
    ring = symmetric_oracle_log_heatmaps(kp, eye, t, _K_SYM, _turns_about_z(180), size=64, sigma=1.0)[0].exp()
    px = torch.arange(64, dtype=torch.float64) - 31.5
    radius = (px[:, None] ** 2 + px[None, :] ** 2).sqrt()  # [v, u]
    mean_radius = float((ring * radius).sum())
    assert abs(mean_radius - 10.0) < 0.1
    quadrants = [float(ring[:32, :32].sum()), float(ring[:32, 32:].sum()), float(ring[32:, :32].sum()),
                 float(ring[32:, 32:].sum())]
    assert max(abs(q - 0.25) for q in quadrants) < 1e-3


def test_symmetric_oracle_rejects_bad_input():
    eye, t = torch.eye(3), torch.tensor([0.0, 0.0, 1.0])
    kp = torch.tensor([[0.01, 0.0, 0.0]])
    with pytest.raises(ValueError, match="symmetries: empty"):
        symmetric_oracle_log_heatmaps(kp, eye, t, _K_SYM, torch.zeros(0, 3, 3), size=16)
    with pytest.raises(ShapeError, match="keypoints"):
        symmetric_oracle_log_heatmaps(kp[:, :2], eye, t, _K_SYM, eye[None], size=16)
    with pytest.raises(ShapeError, match="centre"):
        symmetric_oracle_log_heatmaps(kp, eye, t, _K_SYM, eye[None], size=16, centre=torch.zeros(2))
    with pytest.raises(ValueError, match="sigma"):
        symmetric_oracle_log_heatmaps(kp, eye, t, _K_SYM, eye[None], size=16, sigma=-1.0)


def test_oracle_is_the_log_of_the_training_target():
    """One Gaussian heatmap in kipode: the oracle's exponential is the training target."""
    g = torch.Generator().manual_seed(5)
    kp = torch.rand(3, 16, 2, generator=g, dtype=torch.float64) * 40 + 12  # some near the border
    target = gaussian_heatmaps(kp, 64, sigma=0.7)
    torch.testing.assert_close(oracle_log_heatmaps(kp, 64, 0.7).exp().float(), target, atol=1e-7, rtol=0)


def test_symmetry_mixtures_are_rotations_with_the_identity_first():
    from kipode.objects import default_objects

    mixtures = symmetry_mixtures(default_objects())
    assert set(mixtures) == {2, 4}  # the clamp's half turn and the bowl's turns; the others show no symmetry
    for S in mixtures.values():
        torch.testing.assert_close(S[0], torch.eye(3, dtype=S.dtype))
        torch.testing.assert_close(S @ S.transpose(-1, -2), torch.eye(3, dtype=S.dtype).expand_as(S))
    assert mixtures[4].shape[0] == 180 and mixtures[2].shape[0] == 2
