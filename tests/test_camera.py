import numpy as np
import pytest
import torch

from kipode import ShapeError
from kipode.camera import crop_intrinsics, crop_matrix, project, transform_points
from tests.helpers import BATCH_SHAPES, FLOAT_DTYPES, YCBV_K


@pytest.mark.parametrize("batch", BATCH_SHAPES)
@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_project_matches_formula(batch, dtype):
    g = torch.Generator().manual_seed(0)
    X = torch.rand(*batch, 3, generator=g, dtype=dtype) * 0.2 - 0.1
    X[..., 2] += 1.0
    K = YCBV_K.to(dtype)
    uv = project(X, K)
    assert uv.shape == (*batch, 2) and uv.dtype == dtype
    u = K[0, 0] * X[..., 0] / X[..., 2] + K[0, 2]
    v = K[1, 1] * X[..., 1] / X[..., 2] + K[1, 2]
    torch.testing.assert_close(uv, torch.stack([u, v], -1))


def test_project_accepts_numpy():
    uv = project(np.array([0.0, 0.0, 2.0]), YCBV_K.numpy())
    torch.testing.assert_close(uv, YCBV_K[:2, 2])


def test_project_rejects_bad_input():
    with pytest.raises(ValueError, match="depth"):
        project(torch.tensor([0.0, 0.0, -1.0]), YCBV_K)
    with pytest.raises(ShapeError, match="points"):
        project(torch.zeros(4, 2), YCBV_K)
    with pytest.raises(ValueError, match="K"):
        project(torch.tensor([0.0, 0.0, 1.0]), torch.zeros(3, 3))
    bad = YCBV_K.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="K: must be finite"):
        project(torch.tensor([0.0, 0.0, 1.0]), bad)


def test_transform_points_is_rigid():
    R = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    t = torch.tensor([0.1, 0.2, 0.5])
    X = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    Y = transform_points(R, t, X)
    torch.testing.assert_close(Y, torch.tensor([[0.1, 1.2, 0.5], [0.1, 0.2, 1.5]]))
    # batch: two poses, the same points
    Yb = transform_points(R.expand(2, 3, 3), t.expand(2, 3), X)
    assert Yb.shape == (2, 2, 3)


def test_crop_intrinsics_reprojects_to_crop_pixels():
    """A point's crop pixel equals its image pixel mapped through the crop's affine map."""
    g = torch.Generator().manual_seed(1)
    X = torch.rand(50, 3, generator=g, dtype=torch.float64) * 0.1 - 0.05
    X[:, 2] += 0.8
    box = torch.tensor([250.3, 180.7, 390.3, 320.7], dtype=torch.float64)  # 140 px square
    r = 64
    uv_img = project(X, YCBV_K)
    uv_crop = project(X, crop_intrinsics(YCBV_K, box, r))
    expected = (uv_img - box[:2]) * (r / 140.0) - 0.5
    torch.testing.assert_close(uv_crop, expected)
    # the box's corners land on the crop's outer pixel edges
    A = crop_matrix(box, r)
    corners = torch.tensor([[box[0], box[1], 1.0], [box[2], box[3], 1.0]], dtype=torch.float64)
    torch.testing.assert_close((corners @ A.T)[:, :2], torch.tensor([[-0.5, -0.5], [63.5, 63.5]],
                                                                    dtype=torch.float64))


def test_crop_matrix_agrees_with_cv2_warp():
    """cv2.warpAffine with crop_matrix moves a bright pixel to the predicted crop pixel."""
    cv2 = pytest.importorskip("cv2")
    img = np.zeros((100, 120), np.float32)
    img[40, 70] = 1.0
    box = torch.tensor([49.5, 19.5, 89.5, 59.5], dtype=torch.float64)  # 40 px -> 40 px: no scaling
    A = crop_matrix(box, 40).numpy()
    crop = cv2.warpAffine(img, A[:2], (40, 40), flags=cv2.INTER_LINEAR)
    v, u = np.unravel_index(np.argmax(crop), crop.shape)
    assert (u, v) == (70 - 50, 40 - 20)


def test_crop_matrix_rejects_bad_box():
    with pytest.raises(ValueError, match="box"):
        crop_matrix(torch.tensor([10.0, 10.0, 5.0, 20.0]), 64)
    with pytest.raises(ValueError, match="size"):
        crop_matrix(torch.tensor([0.0, 0.0, 5.0, 5.0]), 0)
