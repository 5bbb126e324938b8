"""The paper's crop protocol (Sec. 4), heatmap targets and a torch ``Dataset`` of crops.

The protocol, for one annotated instance: take the tight box around the object's whole
projection (visible and occluded parts: the instance's ``bbox_obj`` joined with the box of its
projected keypoints), make it square and ``pad`` = 20 % larger, scale it by a factor uniform
in ``1 +- scale_jitter`` (5 %), and shift it by a uniform random offset that keeps the tight box
inside. The crop box (pixel *edge* coordinates) gives the affine map
``A = kipode.camera.crop_matrix(box, r)`` that ``cv2.warpAffine`` applies, and the crop's
intrinsics ``A @ K`` (:func:`kipode.camera.crop_intrinsics`). Before a large down-scale the
region is first shrunk with ``cv2.INTER_AREA`` (no aliasing). The position estimate is the
truth plus uniform noise of ``+- position_noise`` (10 mm) on each axis.

Training (``augment=True``) adds a random rotation of the crop about its centre
(``rotation_deg``), a wider scale jitter (``extra_scale``) and the photometric augmentations
of :mod:`kipode.data.augment`. With a rotation the crop's ``K`` is ``A @ K`` for a rotating
``A``, a valid projection matrix but no longer upper triangular.

Targets: channel ``i`` is an isotropic Gaussian of ``sigma`` pixels at keypoint ``i``'s
projection, normalised to sum 1 over the crop (a softmax of ``-d^2 / (2 sigma^2)``, so a
keypoint outside the crop puts its mass on the nearest border pixels instead of dividing by 0).
``sigma = 0`` gives the Gaussian's limit, the paper's unregularised class (Sec. 3.2): a one-hot
heatmap (:func:`one_hot_heatmaps`) with all the mass on the pixel nearest the keypoint, that is
``(round(u), round(v))`` (halves rounded up) clamped into the crop, so a keypoint outside the crop
(or on its outer half-pixel edge) lands on the nearest border pixel, as the narrow Gaussians do.

Example:
    >>> import numpy as np, torch
    >>> K = np.array([[500.0, 0, 159.5], [0, 500.0, 119.5], [0, 0, 1]])
    >>> kp = torch.tensor([[0.02, 0.0, 0.0], [-0.02, 0.01, 0.0]])
    >>> rgb = np.zeros((240, 320, 3), np.uint8)
    >>> out = crop_record(rgb, K, np.eye(3), [0, 0, 0.5], kp, crop_size=32, seed=0)
    >>> out["image"].shape, out["target"].shape, round(float(out["target"][0].sum()), 4)
    (torch.Size([3, 32, 32]), torch.Size([2, 32, 32]), 1.0)
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from kipode._checks import as_tensor, check_shape
from kipode.camera import crop_matrix
from kipode.data.augment import coarse_dropout, photometric

__all__ = ["crop_box", "crop_record", "check_sigma", "gaussian_log_heatmaps", "gaussian_heatmaps",
           "one_hot_heatmaps", "target_entropy", "CropDataset"]


def check_sigma(sigma, *, zero: bool) -> None:
    """The one rule for a target width: a finite number of pixels, > 0 (``zero``: >= 0, 0 = one-hot)."""
    ok = isinstance(sigma, (int, float)) and not isinstance(sigma, bool) and math.isfinite(sigma)
    if zero and not (ok and sigma >= 0):
        raise ValueError(f"sigma: must be a number of pixels >= 0 (0: one-hot targets), got {sigma!r}")
    if not zero and not (ok and sigma > 0):
        raise ValueError(f"sigma: must be a positive number of pixels (one-hot targets, sigma = 0, have no "
                         f"finite log; see one_hot_heatmaps), got {sigma!r}")


def _points_2d(points_2d) -> torch.Tensor:
    """``points_2d`` as a floating ``(*, 2)`` tensor of finite pixel coordinates (float32 for integers)."""
    pts = as_tensor(points_2d, "points_2d")
    if not pts.is_floating_point():
        pts = pts.to(torch.get_default_dtype())
    check_shape(pts, ("*", 2), "points_2d")
    if not bool(torch.isfinite(pts).all()):
        raise ValueError("points_2d: must be finite")
    return pts


def _check_size(size) -> None:
    if isinstance(size, bool) or not isinstance(size, int) or size < 1:
        raise ValueError(f"size: must be a positive int (pixels), got {size!r}")


def _gaussian_log_weights_1d(x: torch.Tensor, grid: torch.Tensor, sigma: float) -> torch.Tensor:
    """One axis of a target, in log space: the log-softmax of ``-(grid - x)^2 / (2 sigma^2)``.

    ``x`` ``(..., 1)`` positions and ``grid`` ``(G,)`` pixel centres, in pixels; returns ``(..., G)``
    log-weights whose exponentials sum to 1 along the last axis (finite everywhere: no underflow
    to ``-inf`` however narrow the Gaussian).
    """
    return torch.log_softmax(-((grid - x) ** 2) / (2 * sigma**2), dim=-1)


def _check_sigmas(sigma: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Per-point widths ``sigma`` as ``(*, 1)`` beside ``points`` ``(*, 2)``: finite, > 0, broadcastable."""
    if not sigma.is_floating_point() or not bool(torch.isfinite(sigma).all()) or not bool((sigma > 0).all()):
        raise ValueError("sigma: a tensor of widths must hold finite positive pixels, got "
                         f"{sigma.dtype} with min {float(sigma.min()) if sigma.numel() else 'none'}")
    try:
        shape = torch.broadcast_shapes(sigma.shape, points.shape[:-1])
    except RuntimeError:
        shape = None
    if shape != points.shape[:-1]:
        raise ValueError(f"sigma: widths of shape {tuple(sigma.shape)} do not broadcast to the points' "
                         f"{tuple(points.shape[:-1])}")
    return sigma.to(points.dtype)[..., None]


def gaussian_log_heatmaps(points_2d, size: int, sigma: float | torch.Tensor = 1.0) -> torch.Tensor:
    """Log of Gaussian heatmaps at 2-D points, each a log-softmax over a ``size x size`` grid.

    The one Gaussian heatmap of kipode: the training targets (:func:`gaussian_heatmaps`) and the
    ideal network's heatmaps (:mod:`kipode.oracle`) are both made by it. Channel ``i`` is
    ``log softmax_(u, v) (-|(u, v) - k_i|^2 / (2 sigma^2))``; the 2-D softmax of a sum of a ``u``
    and a ``v`` term factorises into two 1-D ones, so it is computed as ``log w_v + log w_u``.
    A point outside the grid still gives a normalised heatmap (its mass on the nearest border).

    Args:
        points_2d: ``(*, 2)`` pixel coordinates ``(u, v)``, pixel centres at integers (typically
            ``(*, N, 2)`` for N keypoints).
        size: the side ``r`` of the heatmaps, pixels.
        sigma: the Gaussian's standard deviation, pixels: one number, or a floating tensor of one
            width per point, broadcastable to ``points_2d``'s ``(*)`` (a heatmap model whose width
            changes from keypoint to keypoint).

    Returns:
        ``(*, r, r)`` log-heatmaps, ``[..., v, u]``, in the dtype of ``points_2d`` (float32 for
        integer input).

    Example:
        >>> h = gaussian_log_heatmaps(torch.tensor([[3.0, 5.0]]), 8)
        >>> h.shape, tuple(int(i) for i in divmod(int(h[0].argmax()), 8)), round(float(h.exp().sum()), 4)
        (torch.Size([1, 8, 8]), (5, 3), 1.0)
    """
    pts = _points_2d(points_2d)
    _check_size(size)
    if isinstance(sigma, torch.Tensor):
        sigma = _check_sigmas(sigma, pts)  # (*, 1): one width per point, beside its (*, 1) coordinate
    else:
        check_sigma(sigma, zero=False)
    grid = torch.arange(size, dtype=pts.dtype, device=pts.device)
    log_wu = _gaussian_log_weights_1d(pts[..., 0:1], grid, sigma)  # (*, r) over u
    log_wv = _gaussian_log_weights_1d(pts[..., 1:2], grid, sigma)  # (*, r) over v
    return log_wv[..., :, None] + log_wu[..., None, :]  # (*, r, r), [v, u]


def one_hot_heatmaps(points_2d, size: int) -> torch.Tensor:
    """One-hot heatmaps: all the mass on the pixel nearest each 2-D point, on a ``size x size`` grid.

    The paper's ground-truth class before its Gaussian regularisation (Sec. 3.2), and the limit of
    :func:`gaussian_heatmaps` as ``sigma -> 0``. The pixel is ``(round(u), round(v))``, halves rounded
    up (``floor(x + 0.5)``; where the Gaussian's limit would split the mass between two pixels, this
    picks the right / lower one), each clamped to ``0 .. size - 1``: a point outside the grid lands
    on the nearest pixel inside it (per-axis clamping *is* the nearest grid point of a square).

    Args:
        points_2d: ``(*, 2)`` pixel coordinates ``(u, v)``, pixel centres at integers (typically
            ``(*, N, 2)`` for N keypoints).
        size: the side ``r`` of the heatmaps, pixels.

    Returns:
        ``(*, r, r)`` heatmaps of 0 and 1, ``[..., v, u]``, in the dtype of ``points_2d`` (float32
        for integer input).

    Example:
        >>> h = one_hot_heatmaps(torch.tensor([[3.4, 5.6], [-2.0, 9.0]]), 8)
        >>> [tuple(int(i) for i in divmod(int(c.argmax()), 8)) for c in h], h.sum((-1, -2)).tolist()
        ([(6, 3), (7, 0)], [1.0, 1.0])
    """
    pts = _points_2d(points_2d)
    _check_size(size)
    nearest = torch.floor(pts + 0.5).clamp(0, size - 1).long()  # (*, 2) pixel (u, v), inside the grid
    index = nearest[..., 1] * size + nearest[..., 0]  # (*,) flat index of [v, u]
    out = torch.zeros((*pts.shape[:-1], size * size), dtype=pts.dtype, device=pts.device)
    out.scatter_(-1, index[..., None], 1.0)
    return out.reshape(*pts.shape[:-1], size, size)  # (*, r, r)


def gaussian_heatmaps(points_2d, size: int, sigma: float = 1.0) -> torch.Tensor:
    """Gaussian heatmaps at 2-D points, each normalised to sum 1 over an ``size x size`` grid.

    The training targets: the exponential of :func:`gaussian_log_heatmaps`, computed in float64;
    ``sigma = 0`` is the Gaussian's limit, the one-hot targets of :func:`one_hot_heatmaps` (the
    pixel nearest the point, clamped into the grid).

    Args:
        points_2d: ``(*, N, 2)`` pixel coordinates ``(u, v)``, pixel centres at integers.
        size: the side ``r`` of the heatmaps.
        sigma: the Gaussian's standard deviation in pixels, >= 0 (0: one-hot).

    Returns:
        ``(*, N, r, r)`` float32 heatmaps, ``heatmap[..., i, v, u]``.

    Example:
        >>> h = gaussian_heatmaps(torch.tensor([[3.0, 5.0]]), 8, sigma=1.0)
        >>> tuple(int(x) for x in np.unravel_index(int(h[0].argmax()), (8, 8)))
        (5, 3)
        >>> float(gaussian_heatmaps(torch.tensor([[3.0, 5.0]]), 8, sigma=0)[0, 5, 3])
        1.0
    """
    check_sigma(sigma, zero=True)
    pts = as_tensor(points_2d, "points_2d", dtype=torch.float64)
    if sigma == 0:
        return one_hot_heatmaps(pts, size).to(torch.float32)
    _check_size(size)
    # exp(log w_v + log w_u) = w_v * w_u: two (N, r) exponentials and one outer product instead of
    # N * r * r exponentials (the same numbers to float64 rounding; a crop's targets cost 10x less).
    grid = torch.arange(size, dtype=torch.float64)
    w_u = _gaussian_log_weights_1d(pts[..., 0:1], grid, sigma).exp()  # (*, r) over u
    w_v = _gaussian_log_weights_1d(pts[..., 1:2], grid, sigma).exp()  # (*, r) over v
    return (w_v[..., :, None] * w_u[..., None, :]).to(torch.float32)  # (*, r, r), [v, u]


def target_entropy(sigma: float, n_keypoints: int = 1, *, samples: int = 256) -> float:
    """The entropy of :func:`gaussian_heatmaps` targets, in nats: the floor of the loss (Eq. 7).

    A target on the pixel grid is a *discretised* Gaussian, whose entropy depends on where the
    keypoint falls inside its pixel and tends to 0 (one pixel holds all the mass) as ``sigma`` shrinks;
    the continuous ``log(2 pi e sigma^2)`` is only right for ``sigma`` of about 0.5 px and more (and
    is negative below 0.24 px). This averages the exact entropy over keypoints placed uniformly
    inside a pixel, far from the crop's border. ``sigma = 0`` (one-hot targets) gives exactly 0.

    Args:
        sigma: the Gaussian's standard deviation in pixels (>= 0; 0: one-hot).
        n_keypoints: N; the targets of N keypoints hold N times the entropy of one.
        samples: sub-pixel offsets per axis averaged over (midpoint rule).

    Returns:
        ``N * E[H(target)]`` in nats.

    Example:
        >>> import math
        >>> round(target_entropy(1.0), 4), round(math.log(2 * math.pi * math.e), 4)  # close at 1 px
        (2.8379, 2.8379)
        >>> round(target_entropy(0.25), 3), round(math.log(2 * math.pi * math.e * 0.25**2), 3)
        (0.411, 0.065)
    """
    check_sigma(sigma, zero=True)
    if not isinstance(n_keypoints, int) or n_keypoints < 1:
        raise ValueError(f"n_keypoints: must be a positive int, got {n_keypoints!r}")
    if not isinstance(samples, int) or samples < 1:
        raise ValueError(f"samples: must be a positive int, got {samples!r}")
    if sigma == 0:
        return 0.0  # one pixel holds all the mass
    half = int(math.ceil(10 * sigma)) + 1  # beyond 10 sigma the weights (< e^-50 of the peak) add nothing
    g = torch.arange(-half, half + 1, dtype=torch.float64)
    offsets = (torch.arange(samples, dtype=torch.float64) + 0.5) / samples  # (S,) position inside its pixel
    log_w = _gaussian_log_weights_1d(offsets[:, None], g, sigma)  # (S, G), the targets' own weights
    # log_w stays finite, so a weight that underflows to 0 contributes 0 * finite = 0 (0 log 0 = 0).
    h_axis = -(log_w.exp() * log_w).sum(-1).mean()  # one axis; the 2-D target is u x v
    return float(n_keypoints * 2 * h_axis)


def _xywh_to_edges(bbox) -> np.ndarray:
    x, y, w, h = (float(v) for v in bbox)
    return np.array([x - 0.5, y - 0.5, x + w - 0.5, y + h - 0.5])


def crop_box(tight, rng: np.random.Generator, *, pad: float = 1.2, scale_jitter: float = 0.05,
             shift: bool = True) -> np.ndarray:
    """The paper's crop box around a tight box: square, ``pad`` times larger, scale-jittered,
    randomly shifted with the tight box kept inside.

    Args:
        tight: ``(left, top, right, bottom)`` in pixel edge coordinates.
        rng: random generator.
        pad: size of the square relative to the tight box's longer side (the paper: 1.2).
        scale_jitter: the side is multiplied by a factor uniform in ``1 +- scale_jitter``.
        shift: shift the box at random (the paper's protocol); ``False`` centres it on the tight box
            (a ground-truth crop, with ``scale_jitter=0``).

    Returns:
        ``(4,)`` crop box ``(left, top, right, bottom)`` in pixel edge coordinates.
    """
    l, t, r, b = (float(v) for v in tight)
    w, h = r - l, b - t
    if not (w > 0 and h > 0):
        raise ValueError(f"tight: needs right > left and bottom > top, got {tight!r}")
    side = max(w, h) * pad * rng.uniform(1 - scale_jitter, 1 + scale_jitter)
    cx, cy = (l + r) / 2, (t + b) / 2
    if shift:  # keeps the tight box inside the crop (when the crop is larger than it)
        cx += rng.uniform(-1, 1) * max(side - w, 0.0) / 2
        cy += rng.uniform(-1, 1) * max(side - h, 0.0) / 2
    return np.array([cx - side / 2, cy - side / 2, cx + side / 2, cy + side / 2])


def _warp(rgb: np.ndarray, A: np.ndarray, size: int, side: float) -> np.ndarray:
    """``cv2.warpAffine(rgb, A[:2], (size, size))``, area-shrinking the source region first when the
    crop scales the image down by more than 2 (bilinear warping would alias)."""
    scale = size / side  # crop pixels per image pixel
    if scale >= 0.5:
        return cv2.warpAffine(rgb, A[:2], (size, size), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT)
    H, W = rgb.shape[:2]
    Ainv = np.linalg.inv(A)
    e = size - 0.5
    corners = np.array([[-0.5, -0.5, 1], [e, -0.5, 1], [-0.5, e, 1], [e, e, 1]])  # crop edges
    img_corners = corners @ Ainv.T
    x0 = int(np.clip(np.floor(img_corners[:, 0].min()) - 2, 0, W))
    x1 = int(np.clip(np.ceil(img_corners[:, 0].max()) + 2, 0, W))
    y0 = int(np.clip(np.floor(img_corners[:, 1].min()) - 2, 0, H))
    y1 = int(np.clip(np.ceil(img_corners[:, 1].max()) + 2, 0, H))
    if x1 - x0 < 1 or y1 - y0 < 1:
        return np.zeros((size, size) + rgb.shape[2:], dtype=rgb.dtype)
    sub = rgb[y0:y1, x0:x1]
    g = 2 * scale
    nw, nh = max(1, int(round((x1 - x0) * g))), max(1, int(round((y1 - y0) * g)))
    small = cv2.resize(sub, (nw, nh), interpolation=cv2.INTER_AREA)
    gx, gy = nw / (x1 - x0), nh / (y1 - y0)
    # image px -> sub px (shift) -> small px (u_s = g (u + 0.5) - 0.5, pixel centres at integers)
    M = np.array([[gx, 0, gx * (0.5 - x0) - 0.5], [0, gy, gy * (0.5 - y0) - 0.5], [0, 0, 1]])
    A_small = A @ np.linalg.inv(M)
    return cv2.warpAffine(small, A_small[:2], (size, size), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT)


def crop_record(rgb, K, R, t, keypoints, *, crop_size: int = 64, seed=None, rng=None, bbox_obj=None,
                augment: bool = False, sigma: float = 1.0, position_noise: float = 0.010,
                scale_jitter: float = 0.05, pad: float = 1.2, rotation_deg: float = 15.0,
                extra_scale: float = 0.10, shift: bool = True, cutout: float = 0.0) -> dict:
    """Crop one object instance by the paper's protocol, with its heatmap targets.

    Args:
        rgb: ``(H, W, 3)`` uint8 image.
        K: ``(3, 3)`` image intrinsics.
        R: ``(3, 3)`` rotation ``cam_R_obj``; t: ``(3,)`` translation in metres.
        keypoints: ``(N, 3)`` object-frame keypoints, metres.
        crop_size: the crop's side ``r`` in pixels.
        seed, rng: the randomness (an ``np.random.Generator`` or a seed for one; one of them).
        bbox_obj: optional BOP box ``[x, y, w, h]`` of the whole silhouette; joined with the box of
            the projected keypoints to form the tight box.
        augment: add training augmentations (crop rotation, wider scale jitter, photometric).
        sigma: the targets' standard deviation in crop pixels; 0: one-hot targets, the pixel nearest
            each projected keypoint clamped into the crop (:func:`one_hot_heatmaps`).
        position_noise: half-width in metres of the uniform noise of ``t_est`` on each axis.
        scale_jitter: the protocol's scale jitter (+- 5 %).
        pad: crop side relative to the tight box's longer side (1.2).
        rotation_deg, extra_scale: with ``augment``: the crop's rotation range (+- degrees) and a
            further scale jitter.
        shift: shift the crop box at random (``False``, with ``scale_jitter=0`` and
            ``position_noise=0``: a ground-truth crop).
        cutout: with ``augment``, the probability of coarse dropout after the photometric
            augmentations (:func:`kipode.data.augment.coarse_dropout`); 0 draws nothing more, so the
            crops stay those of earlier versions.

    Returns:
        dict of ``image`` (3, r, r) float32 RGB in [0, 1]; ``target`` (N, r, r) float32; ``K`` (3, 3)
        float32 crop intrinsics; ``R`` (3, 3), ``t`` (3,), ``t_est`` (3,) float32 (metres);
        ``keypoints_2d`` (N, 2) float32 crop pixel coordinates; ``box`` (4,) float32 crop box
        ``(left, top, right, bottom)`` in image pixel edge coordinates.
    """
    if rng is None:
        rng = np.random.default_rng(seed)
    elif seed is not None:
        raise ValueError("seed, rng: give one of them, not both")
    img = np.asarray(rgb)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"rgb: expected an (H, W, 3) image, got shape {img.shape}")
    if not isinstance(crop_size, int) or crop_size < 4:
        raise ValueError(f"crop_size: must be an int >= 4, got {crop_size!r}")
    Km = as_tensor(K, "K", dtype=torch.float64)
    Rm = as_tensor(R, "R", dtype=torch.float64)
    tv = as_tensor(t, "t", dtype=torch.float64)
    kp = as_tensor(keypoints, "keypoints", dtype=torch.float64)
    check_shape(Km, (3, 3), "K")
    check_shape(Rm, (3, 3), "R")
    check_shape(tv, (3,), "t")
    check_shape(kp, (None, 3), "keypoints")
    Km, Rm, tv, kp = Km.numpy(), Rm.numpy(), tv.numpy(), kp.numpy()
    P = kp @ Rm.T + tv  # (N, 3) camera frame
    if (P[:, 2] <= 0).any():
        raise ValueError("R, t: some keypoints lie behind the camera")
    uvw = P @ Km.T
    uv = uvw[:, :2] / uvw[:, 2:3]  # (N, 2) image pixels
    tight = np.array([uv[:, 0].min() - 0.5, uv[:, 1].min() - 0.5, uv[:, 0].max() + 0.5, uv[:, 1].max() + 0.5])
    if bbox_obj is not None and np.all(np.asarray(bbox_obj)[2:] > 0):
        e = _xywh_to_edges(bbox_obj)
        tight = np.array([min(tight[0], e[0]), min(tight[1], e[1]), max(tight[2], e[2]), max(tight[3], e[3])])
    box = crop_box(tight, rng, pad=pad, scale_jitter=scale_jitter, shift=shift)
    A = crop_matrix(torch.from_numpy(box), crop_size).numpy()
    if augment:
        # Rotate / rescale the crop about its centre; redraw (up to 10 times) while that would push a
        # keypoint out of the crop, else keep the protocol's crop.
        c = (crop_size - 1) / 2
        shift = np.array([[1, 0, c], [0, 1, c], [0, 0, 1]])
        for _ in range(10):
            a = np.deg2rad(rng.uniform(-rotation_deg, rotation_deg)) if rotation_deg > 0 else 0.0
            s = rng.uniform(1 - extra_scale, 1 + extra_scale) if extra_scale > 0 else 1.0
            rot = np.array([[s * np.cos(a), -s * np.sin(a), 0], [s * np.sin(a), s * np.cos(a), 0], [0, 0, 1]])
            A_aug = shift @ rot @ np.linalg.inv(shift) @ A
            q = uv @ A_aug[:2, :2].T + A_aug[:2, 2]
            if (q >= -0.5).all() and (q <= crop_size - 0.5).all():
                A = A_aug
                break
    crop = _warp(img, A, crop_size, side=crop_size / float(np.sqrt(abs(np.linalg.det(A[:2, :2])))))
    image = crop.astype(np.float32) / 255.0
    if augment:
        image = photometric(image, rng)
        if cutout > 0 and rng.random() < cutout:
            image = coarse_dropout(image, rng)
    K_crop = A @ Km
    uv_crop = uv @ A[:2, :2].T + A[:2, 2]
    t_est = tv + rng.uniform(-position_noise, position_noise, 3)
    return {
        "image": torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1))),
        "target": gaussian_heatmaps(torch.from_numpy(uv_crop.astype(np.float32)), crop_size, sigma),
        "K": torch.from_numpy(K_crop.astype(np.float32)),
        "R": torch.from_numpy(Rm.astype(np.float32)),
        "t": torch.from_numpy(tv.astype(np.float32)),
        "t_est": torch.from_numpy(t_est.astype(np.float32)),
        "keypoints_2d": torch.from_numpy(uv_crop.astype(np.float32)),
        "box": torch.from_numpy(box.astype(np.float32)),
    }


class CropDataset(Dataset):
    """A torch ``Dataset`` of crops of BOP records, by the paper's protocol, with heatmap targets.

    Args:
        records: a sequence of records with ``rgb``, ``K``, ``R``, ``t``, ``obj_id`` (and optionally
            ``bbox_obj``), e.g. a :class:`kipode.data.bop.BopDataset`.
        keypoints: ``{obj_id: (N, 3) keypoints in metres}``; the same ``N`` for every object.
        crop_size: crop side ``r`` in pixels.
        augment: training augmentations (see :func:`crop_record`); without, the evaluation protocol.
        seed: item ``i`` draws from ``default_rng([seed, epoch, i])``: deterministic for
            ``(seed, epoch, index)``; :meth:`set_epoch` changes the epoch (0 at first).
        sigma, position_noise, scale_jitter: as in :func:`crop_record` (``sigma = 0``: one-hot targets).
        **crop_kwargs: further keywords of :func:`crop_record` (``pad``, ``rotation_deg``, ``extra_scale``,
            ``shift``, ``cutout``).

    Each item is the dict of :func:`crop_record` plus ``"obj_id"`` (int); the default collate
    stacks a batch.
    """

    def __init__(self, records, keypoints: dict, *, crop_size: int = 64, augment: bool = False,
                 seed: int = 0, sigma: float = 1.0, position_noise: float = 0.010, scale_jitter: float = 0.05,
                 **crop_kwargs):
        self.records = records
        if not isinstance(keypoints, dict) or not keypoints:
            raise ValueError("keypoints: must be a non-empty dict {obj_id: (N, 3) tensor}")
        self.keypoints = {}
        n = None
        for k, v in keypoints.items():
            v = as_tensor(v, f"keypoints[{k}]", dtype=torch.float64)
            check_shape(v, (None, 3), f"keypoints[{k}]")
            if n is not None and v.shape[0] != n:
                raise ValueError(f"keypoints: every object needs the same number of keypoints, got {n} and "
                                 f"{v.shape[0]} (obj_id {k})")
            n = v.shape[0]
            self.keypoints[int(k)] = v
        missing = sorted({int(r.obj_id) for r in records} - set(self.keypoints))
        if missing:
            raise ValueError(f"keypoints: no keypoints for obj_ids {missing} of the records; "
                             f"given: {sorted(self.keypoints)}")
        allowed = {"pad", "rotation_deg", "extra_scale", "shift", "cutout"}
        if set(crop_kwargs) - allowed:
            raise TypeError(f"CropDataset: unexpected keywords {sorted(set(crop_kwargs) - allowed)}; "
                            f"allowed: {sorted(allowed)}")
        check_sigma(sigma, zero=True)
        self.crop_size, self.augment, self.seed = int(crop_size), bool(augment), int(seed)
        self.sigma, self.position_noise, self.scale_jitter = sigma, position_noise, scale_jitter
        self.crop_kwargs = crop_kwargs
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Use the randomness of epoch ``epoch`` (new augmentations each epoch, still reproducible)."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, i: int) -> dict:
        if not -len(self) <= i < len(self):
            raise IndexError(f"index {i} out of range for {len(self)} crops")
        i = i % len(self)
        rec = self.records[i]
        rng = np.random.default_rng([self.seed, self.epoch, i])
        out = crop_record(rec.rgb, rec.K, rec.R, rec.t, self.keypoints[int(rec.obj_id)],
                          crop_size=self.crop_size, rng=rng, bbox_obj=getattr(rec, "bbox_obj", None),
                          augment=self.augment, sigma=self.sigma, position_noise=self.position_noise,
                          scale_jitter=self.scale_jitter, **self.crop_kwargs)
        out["obj_id"] = int(rec.obj_id)
        return out
