"""Pinhole camera geometry in OpenCV's convention, and the intrinsics of image crops.

Conventions (see DESIGN.md): x right, y down, z forward; a point ``(X, Y, Z)`` in the
camera frame projects to ``u = fx * X / Z + cx``, ``v = fy * Y / Z + cy``; the centre
of pixel (row v, column u) lies at the integer coordinates ``(u, v)``, so pixel
``(0, 0)`` covers ``[-0.5, 0.5] x [-0.5, 0.5]``. Units: metres and pixels.

A crop is described by a box of *edge* coordinates ``(left, top, right, bottom)`` in
the image: the crop of size ``r`` maps ``left`` to the left edge of crop pixel 0 and
``right`` to the right edge of crop pixel ``r - 1``. The affine map from image pixel
coordinates to crop pixel coordinates is :func:`crop_matrix`; it can be handed to
``cv2.warpAffine`` unchanged (OpenCV uses the same pixel-centre convention).
"""

from __future__ import annotations

import torch

from kipode._checks import as_tensor, check_finite, check_shape

__all__ = [
    "transform_points",
    "project",
    "crop_matrix",
    "crop_intrinsics",
    "check_intrinsics",
    "crop_view_rotation",
]


def check_intrinsics(K: torch.Tensor, name: str = "K") -> None:
    """Raise a ``ValueError`` naming ``name`` unless ``K`` is a finite, invertible (*, 3, 3) matrix
    whose last row is ``(0, 0, 1)`` and whose focal lengths are positive."""
    check_shape(K, ("*", 3, 3), name)
    check_finite(K, name)
    last = K[..., 2, :]
    want = torch.tensor([0.0, 0.0, 1.0], dtype=K.dtype, device=K.device)
    if not torch.allclose(last, want.expand_as(last)):
        raise ValueError(f"{name}: the last row of a pinhole intrinsic matrix must be (0, 0, 1)")
    if bool((K[..., 0, 0] <= 0).any()) or bool((K[..., 1, 1] <= 0).any()):
        raise ValueError(f"{name}: is singular or mirrored: focal lengths fx = K[0, 0] and "
                         "fy = K[1, 1] must be positive")


def transform_points(R, t, points) -> torch.Tensor:
    """Map points from the object frame to the camera frame: ``R @ X + t``.

    Args:
        R: rotation ``cam_R_obj``, shape ``(*, 3, 3)``.
        t: translation ``cam_t_obj`` in metres, shape ``(*, 3)``.
        points: object-frame points in metres, shape ``(*, N, 3)``.

    Returns:
        Camera-frame points in metres, shape ``(*, N, 3)`` (batch dims broadcast).

    Example:
        >>> transform_points(torch.eye(3), torch.tensor([0.0, 0.0, 1.0]), torch.zeros(1, 3))
        tensor([[0., 0., 1.]])
    """
    R = as_tensor(R, "R")
    t = as_tensor(t, "t", dtype=R.dtype)
    points = as_tensor(points, "points", dtype=R.dtype)
    check_shape(R, ("*", 3, 3), "R")
    check_shape(t, ("*", 3), "t")
    check_shape(points, ("*", None, 3), "points")
    return points @ R.transpose(-1, -2) + t[..., None, :]


def project(points, K) -> torch.Tensor:
    """Project camera-frame points to pixel coordinates with a pinhole camera.

    Args:
        points: camera-frame points in metres, shape ``(*, 3)``; depth ``Z`` must be positive.
        K: intrinsic matrix, shape ``(*, 3, 3)`` broadcastable against ``points``' batch.

    Returns:
        Pixel coordinates ``(u, v)``, shape ``(*, 2)``, pixel centres at integers.

    Raises:
        ValueError: if a depth is zero or negative (the point is behind the camera).

    Example:
        >>> K = torch.tensor([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
        >>> project(torch.tensor([0.1, 0.0, 1.0]), K)
        tensor([42., 24.])
    """
    points = as_tensor(points, "points")
    K = as_tensor(K, "K", dtype=points.dtype)
    check_shape(points, ("*", 3), "points")
    check_intrinsics(K)
    z = points[..., 2]
    if bool((z <= 0).any()):
        raise ValueError(f"points: {int((z <= 0).sum())} points have zero or negative depth Z; "
                         "every point must lie in front of the camera (Z > 0)")
    uvw = (K @ points[..., None])[..., 0]  # (*, 3)
    return uvw[..., :2] / uvw[..., 2:3]


def crop_matrix(box, size: int) -> torch.Tensor:
    """The affine map from image pixel coordinates to the pixel coordinates of a crop.

    Args:
        box: crop box ``(left, top, right, bottom)`` in image pixel *edge* coordinates,
            shape ``(*, 4)``; ``right > left`` and ``bottom > top``.
        size: the crop's side ``r`` in pixels (the crop is ``r x r``).

    Returns:
        ``A`` of shape ``(*, 3, 3)`` with ``[u', v', 1] = A @ [u, v, 1]``; ``A[..., :2, :]``
        is the matrix for ``cv2.warpAffine(image, A[:2], (r, r))``.

    Example:
        >>> crop_matrix(torch.tensor([-0.5, -0.5, 63.5, 63.5]), 64)
        tensor([[1., 0., 0.],
                [0., 1., 0.],
                [0., 0., 1.]])
    """
    box = as_tensor(box, "box")
    if not box.is_floating_point():
        box = box.to(torch.get_default_dtype())
    check_shape(box, ("*", 4), "box")
    check_finite(box, "box")
    if not isinstance(size, int) or size < 1:
        raise ValueError(f"size: must be a positive int (the crop side in pixels), got {size!r}")
    left, top, right, bottom = box.unbind(-1)
    if bool((right <= left).any()) or bool((bottom <= top).any()):
        raise ValueError("box: needs right > left and bottom > top (left, top, right, bottom)")
    sx = size / (right - left)
    sy = size / (bottom - top)
    A = torch.zeros(*box.shape[:-1], 3, 3, dtype=box.dtype, device=box.device)
    # Edge `left` goes to the crop's left edge at -0.5 (pixel centres at integers).
    A[..., 0, 0] = sx
    A[..., 0, 2] = -left * sx - 0.5
    A[..., 1, 1] = sy
    A[..., 1, 2] = -top * sy - 0.5
    A[..., 2, 2] = 1.0
    return A


def crop_intrinsics(K, box, size: int) -> torch.Tensor:
    """The intrinsic matrix of an ``r x r`` crop of an image: ``crop_matrix(box, r) @ K``.

    Args:
        K: the full image's intrinsics, shape ``(*, 3, 3)``.
        box: crop box ``(left, top, right, bottom)`` in image pixel edge coordinates, ``(*, 4)``.
        size: crop side ``r`` in pixels.

    Returns:
        The crop's intrinsics, shape ``(*, 3, 3)``: projecting with it gives crop pixel coordinates.

    Example:
        >>> K = torch.tensor([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
        >>> crop_intrinsics(K, torch.tensor([15.75, 7.75, 47.75, 39.75]), 64)
        tensor([[200.,   0.,  32.],
                [  0., 200.,  32.],
                [  0.,   0.,   1.]])
    """
    K = as_tensor(K, "K")
    check_intrinsics(K)
    A = crop_matrix(as_tensor(box, "box", dtype=K.dtype), size)
    return A @ K


def crop_view_rotation(K, size: int) -> torch.Tensor:
    """The rotation ``view_R_cam`` of the virtual camera that looks through the centre of a crop.

    A crop is a view of its own: its optical axis is the ray through the crop's centre pixel
    ``c = (r - 1) / 2`` and its x axis points along the crop's ``+u`` direction there. Turned by
    ``view_R_cam``, an object's rotation ``cam_R_obj`` becomes ``view_R_obj = view_R_cam @ cam_R_obj``:
    the rotation the crop's pixels show, the same for an object anywhere in the image and for a
    crop rotated in-plane (the training augmentation). A method that reads the rotation from the
    crop's appearance alone (IPDF, :mod:`kipode.baselines.ipdf`) predicts ``view_R_obj``; Ki-Pode's
    heatmaps need no such turn, since they carry the crop's intrinsics ``K`` into the likelihood.

    Args:
        K: ``(*, 3, 3)`` intrinsics of the crop (:func:`crop_intrinsics`), pixels; an in-plane
            rotated crop's ``K`` (a rotation of pixel coordinates times ``K``) is fine.
        size: the crop side ``r`` in pixels.

    Returns:
        ``(*, 3, 3)`` rotation matrices, rows the view's x, y, z axes in camera coordinates
        (dtype and device of ``K``). The identity for a crop whose principal point is its centre
        and whose pixel axes are the image's.

    Example:
        >>> K = torch.tensor([[200.0, 0, 31.5], [0, 200.0, 31.5], [0, 0, 1]])
        >>> crop_view_rotation(K, 64)
        tensor([[1., 0., 0.],
                [0., 1., 0.],
                [0., 0., 1.]])
    """
    K = as_tensor(K, "K")
    if not K.is_floating_point():
        K = K.to(torch.get_default_dtype())
    check_shape(K, ("*", 3, 3), "K")
    check_finite(K, "K")
    if isinstance(size, bool) or not isinstance(size, int) or size < 1:
        raise ValueError(f"size: must be a positive int (the crop side in pixels), got {size!r}")
    c = (size - 1) / 2
    K_inv = torch.linalg.inv(K)  # (*, 3, 3)
    z = K_inv @ torch.tensor([c, c, 1.0], dtype=K.dtype, device=K.device)  # ray through the centre
    z = z / torch.linalg.norm(z, dim=-1, keepdim=True)
    e = K_inv[..., :, 0]  # the direction one pixel along +u moves the ray
    x = e - (e * z).sum(-1, keepdim=True) * z  # its part orthogonal to the axis
    x = x / torch.linalg.norm(x, dim=-1, keepdim=True)
    y = torch.cross(z, x, dim=-1)  # right-handed: x right, y down, z forward
    return torch.stack([x, y, z], dim=-2)
