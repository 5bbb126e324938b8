"""The unnormalised log-likelihood of poses from keypoint heatmaps (Eq. 3, 4 and 6).

Eq. 3 says a pose ``theta = (R, t)`` is as likely as the configuration ``k_theta`` of its
projected keypoints: ``p(theta | I) = p(k_theta | I)``. The network gives only the marginals
``p(k_i | I)`` (one log-softmax heatmap per keypoint), so the joint is approximated by

* Eq. 4, independence:  ``log p = sum_i log p(k_theta,i | I)``  (:class:`~kipode.approximations.Independent`);
* Eq. 6, strong coupling: ``log p = (1/N) sum_i log p(k_theta,i | I)``
  (:class:`~kipode.approximations.Coupled`, the default), the conservative choice of the paper;
* any approximation of :mod:`kipode.approximations` (``Tau``, ``Robust``, ``Calibrated``, the
  per-crop rules, yours): ``approx(table, context)`` maps the per-keypoint table ``(..., N)`` of
  ``log p(k_theta,i | I)`` to the pose's log-likelihood ``(...)``, with the crop's
  :class:`~kipode.approximations.CropContext`.

The public functions also read the edges' spellings (``"coupled"``, ``"tau=8"``, a number, a plain
callable) through :func:`kipode.approximations.parse_approximation`, once, on entry.

Heatmap look-up. ``log_heatmaps[i, v, u]`` is the log-probability of keypoint ``i`` falling in
the pixel whose centre is at integer ``(u, v)`` (OpenCV convention, see :mod:`kipode.camera`).
A projection between pixel centres is read by *bilinear interpolation of the log-probabilities*
(``interpolation="bilinear"``, the default) or from the pixel holding it (``"nearest"``).
Interpolating the logs keeps a Gaussian-like peak Gaussian-like between pixels (interpolating
probabilities would give a tent with heavy tails), needs no exp or log per look-up and never
underflows. A projection inside the crop but less than half a pixel from its edge (between the
outer pixel centres and the crop's border) reads the edge pixels.

The out-of-crop floor. The network only sees the crop, so a keypoint projecting outside it
(``u`` or ``v`` outside ``[-0.5, r - 0.5]``) gets a conservative floor instead of ``-inf``:
the smallest log-probability of that channel inside the crop, as if it fell on the least likely
pixel, never below :data:`MIN_LOG_PROB`. Every per-keypoint value is at least this floor
(:func:`out_of_crop_floor`), so nothing is ever ``-inf`` or NaN.

The SE(3) grid of section 3.3. :func:`grid_log_likelihood` evaluates every rotation of a
batch against a grid of ``T x T`` translations ``t_est + (dx, dy, 0)`` in the image plane and
returns ``log sum_t exp(log p(R, t))``, the rotation marginal before normalisation. Since the
offsets change neither the depth ``Z`` nor mix the axes, ``u`` depends only on ``dx`` and ``v``
only on ``dy``: the projection and index arithmetic is done for ``T + T`` values per rotation and
keypoint instead of ``T * T``, and only the gathers and the reduction run over the full product.
Rotations are processed in chunks (bounded memory), in two stages: indices and weights
``(m, T, N)``, then gathers, interpolation and the reductions over ``(m, T, T, N)``. How this
runs fast (look-up tables, ``torch.compile``, chunk sizes, the eager fallback) is the private
:mod:`kipode._kernels`; nothing there changes a result beyond float rounding. An approximation
says how it runs (:meth:`kipode.approximations.Approximation.kernel`): as per-keypoint weights in
the fused built-in kernel (Eq. 4, Eq. 6, tau, the entropy weights), or as a callable that gets the
gathered table ``(m, T_y, T_x, N)`` of each chunk; under ``torch.compile`` a context-free
callable's stage is compiled with it (falling back to the eager gathers, with a warning, when it
cannot be traced).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from kipode._checks import (
    ShapeError,
    as_tensor,
    check_finite,
    check_shape,
    flatten_batch_dims,
    is_positive_int,
    unflatten_batch_dims,
)
from kipode._kernels import grid_logsumexp, lookup_tables, pixel_index, read
from kipode.approximations import Approximation, Coupled, CropContext, check_output, parse_approximation
from kipode.camera import check_intrinsics

__all__ = [
    "MIN_LOG_PROB",
    "COUPLED",
    "INTERPOLATIONS",
    "check_log_heatmaps",
    "out_of_crop_floor",
    "per_keypoint_log_likelihood",
    "pose_log_likelihood",
    "translation_offsets",
    "translation_grid",
    "grid_log_likelihood",
]

#: The lowest per-keypoint log-probability ever returned (a pixel with ``-inf`` reads as this).
MIN_LOG_PROB = -100.0
#: The default approximation, Eq. 6 (:class:`kipode.approximations.Coupled`).
COUPLED = Coupled()
#: The heatmap look-ups.
INTERPOLATIONS = ("bilinear", "nearest")

_NORMALISATION_ATOL = 1e-3  # |logsumexp - 0| allowed per channel (float32 log_softmax is ~1e-6)


# --------------------------------------------------------------------------- validation


def _check_interpolation(interpolation) -> str:
    if interpolation not in INTERPOLATIONS:
        raise ValueError(f"interpolation: expected one of {INTERPOLATIONS}, got {interpolation!r}")
    return interpolation


def check_log_heatmaps(log_heatmaps, name: str = "log_heatmaps") -> torch.Tensor:
    """Validate log-heatmaps and return them as a float tensor ``(N, r, r)``.

    Each channel must be a log-softmax over its ``r * r`` pixels: no NaN, no ``+inf``, not all
    ``-inf``, and ``logsumexp`` over the pixels within 1e-3 of 0.

    Raises:
        ShapeError, ValueError: naming ``name`` and the offending channel.
    """
    h = as_tensor(log_heatmaps, name)
    if not h.is_floating_point():
        raise TypeError(f"{name}: must be a floating tensor (log-probabilities), got {h.dtype}")
    check_shape(h, (None, None, None), name)
    n, r1, r2 = h.shape
    if r1 != r2 or r1 < 2 or n < 1:
        raise ShapeError(f"{name}: expected shape (N, r, r) with N >= 1 and r >= 2, got {tuple(h.shape)}")
    if bool(torch.isnan(h).any()):
        raise ValueError(f"{name}: contains {int(torch.isnan(h).sum())} NaN values")
    if bool((h == math.inf).any()):
        raise ValueError(f"{name}: contains +inf; expected log-probabilities (<= 0)")
    flat = h.reshape(n, -1)
    dead = torch.isinf(flat).all(-1)
    if bool(dead.any()):
        raise ValueError(f"{name}: channel(s) {dead.nonzero().flatten().tolist()} are -inf everywhere "
                         "(zero probability on every pixel)")
    lse = torch.logsumexp(flat.to(torch.float64), -1)
    bad = (lse.abs() > _NORMALISATION_ATOL).nonzero().flatten()
    if len(bad):
        c = int(bad[0])
        raise ValueError(f"{name}: channel {c} is not normalised (logsumexp over its pixels is "
                         f"{float(lse[c]):.4g}, expected 0); pass "
                         "torch.log_softmax(logits.flatten(-2), -1).view_as(logits)")
    return h


def out_of_crop_floor(log_heatmaps) -> torch.Tensor:
    """The log-likelihood a keypoint gets when it projects outside the crop, per channel.

    The smallest log-probability of the channel inside the crop, as if the keypoint fell on its
    least likely pixel (conservative: never ``-inf``), but never below :data:`MIN_LOG_PROB`.
    Every per-keypoint log-likelihood returned by this module is at least this floor.

    Args:
        log_heatmaps: ``(N, r, r)`` log-softmax heatmaps.

    Returns:
        ``(N,)`` floors, in the heatmaps' dtype.

    Example:
        >>> h = torch.log_softmax(torch.tensor([[[0.0, 1.0], [2.0, 3.0]]]).flatten(1), -1).view(1, 2, 2)
        >>> out_of_crop_floor(h)
        tensor([-3.4402])
    """
    h = check_log_heatmaps(log_heatmaps)
    return h.reshape(h.shape[0], -1).amin(-1).clamp(min=MIN_LOG_PROB)


def _intrinsics(K, dtype, device) -> torch.Tensor:
    K = as_tensor(K, "K", dtype=dtype, device=device)
    check_shape(K, (3, 3), "K")
    check_intrinsics(K, "K")
    if abs(float(torch.linalg.det(K.to(torch.float64)))) < 1e-12:
        raise ValueError("K: is singular")
    return K


def _keypoints(keypoints, n: int, dtype, device) -> torch.Tensor:
    kp = as_tensor(keypoints, "keypoints", dtype=dtype, device=device)
    check_shape(kp, (n, 3), "keypoints")
    check_finite(kp, "keypoints")
    return kp


# --------------------------------------------------------------------------- look-up


def _lookup(tables, r: int, u: torch.Tensor, v: torch.Tensor, interpolation: str) -> torch.Tensor:
    """Per-keypoint log-likelihoods at pixel coordinates ``u, v`` of shape ``(B, N)``."""
    n = u.shape[-1]
    iu, iv, wu, wv = pixel_index(u, v, r, interpolation == "bilinear")
    base = torch.arange(n, device=u.device, dtype=torch.int32) * (r + 1) ** 2
    idx = base + iv * (r + 1) + iu
    return read(tables, idx, wu, wv)


def _project_keypoints(kp, R, t, K, name_R="R", name_t="t"):
    """Camera-frame keypoints ``(B, N, 3)`` -> pixel ``u, v`` ``(B, N)``, checking the depth."""
    X = torch.einsum("bij,nj->bni", R, kp) + t[:, None, :]  # (B, N, 3)
    Z = X[..., 2]
    if bool((Z <= 0).any()):
        raise ValueError(f"{name_R}, {name_t}: {int((Z <= 0).sum())} keypoints have zero or negative depth "
                         "(behind the camera); every keypoint must satisfy Z > 0")
    u = (K[0, 0] * X[..., 0] + K[0, 1] * X[..., 1]) / Z + K[0, 2]
    v = K[1, 1] * X[..., 1] / Z + K[1, 2]
    return u, v


def _pose_inputs(log_heatmaps, keypoints, R, t, K):
    h = check_log_heatmaps(log_heatmaps)
    R = as_tensor(R, "R")
    t = as_tensor(t, "t")
    check_shape(R, ("*", 3, 3), "R")
    check_shape(t, ("*", 3), "t")
    dtype = h.dtype
    for x in (R, t):
        if x.is_floating_point():
            dtype = torch.promote_types(dtype, x.dtype)
    R = R.to(dtype=dtype, device=h.device)
    t = t.to(dtype=dtype, device=h.device)
    check_finite(R, "R")
    check_finite(t, "t")
    batch = torch.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    R = R.expand(*batch, 3, 3)
    t = t.expand(*batch, 3)
    kp = _keypoints(keypoints, h.shape[0], dtype, h.device)
    K = _intrinsics(K, dtype, h.device)
    return h, kp, R, t, K, batch, dtype


def per_keypoint_log_likelihood(log_heatmaps, keypoints, R, t, K, interpolation="bilinear") -> torch.Tensor:
    """``log p(k_theta,i | I)`` for every keypoint of every pose: the heatmap value at its projection.

    Args:
        log_heatmaps: ``(N, r, r)`` log-softmax heatmaps, ``[i, v, u]``.
        keypoints: ``(N, 3)`` object-frame keypoints, metres.
        R: rotations ``cam_R_obj`` ``(*, 3, 3)``.
        t: translations ``cam_t_obj`` ``(*, 3)``, metres; batch dims broadcast against ``R``'s.
        K: ``(3, 3)`` intrinsics of the crop.
        interpolation: ``"bilinear"`` (of the log-probabilities) or ``"nearest"``.

    Returns:
        ``(*, N)`` log-probabilities, each at least :func:`out_of_crop_floor` of its channel.

    Raises:
        ValueError: a keypoint lies at or behind the camera plane (``Z <= 0``), bad heatmaps or K.

    Example:
        >>> h = torch.full((2, 4, 4), -math.log(16.0))  # uniform heatmaps
        >>> kp = torch.tensor([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]])
        >>> K = torch.tensor([[100.0, 0.0, 1.5], [0.0, 100.0, 1.5], [0.0, 0.0, 1.0]])
        >>> per_keypoint_log_likelihood(h, kp, torch.eye(3), torch.tensor([0.0, 0.0, 1.0]), K)
        tensor([-2.7726, -2.7726])
    """
    interpolation = _check_interpolation(interpolation)
    h, kp, R, t, K, batch, dtype = _pose_inputs(log_heatmaps, keypoints, R, t, K)
    tables = lookup_tables(h, out_of_crop_floor(h), dtype)
    Rf, _ = flatten_batch_dims(R, end_dim=-3)
    tf, _ = flatten_batch_dims(t, end_dim=-2)
    n, r = h.shape[0], h.shape[-1]
    chunk = max(1, (1 << 20) // n)  # bound the temporaries to ~1 M look-ups
    out = []
    for b0 in range(0, Rf.shape[0], chunk):
        u, v = _project_keypoints(kp, Rf[b0:b0 + chunk], tf[b0:b0 + chunk], K)
        out.append(_lookup(tables, r, u, v, interpolation))
    res = torch.cat(out) if out else torch.zeros(0, n, dtype=dtype, device=h.device)
    return unflatten_batch_dims(res, batch)


def pose_log_likelihood(log_heatmaps, keypoints, R, t, K, approx: Approximation = COUPLED,
                        interpolation="bilinear", *, context: CropContext | None = None) -> torch.Tensor:
    """The unnormalised log-likelihood of poses: ``(1/tau) sum_i log p(k_theta,i | I)`` (Eq. 4, 6).

    Args:
        log_heatmaps: ``(N, r, r)`` log-softmax heatmaps, ``[i, v, u]``.
        keypoints: ``(N, 3)`` object-frame keypoints, metres.
        R: rotations ``cam_R_obj`` ``(*, 3, 3)``.
        t: translations ``cam_t_obj`` ``(*, 3)``, metres; batch dims broadcast against ``R``'s.
        K: ``(3, 3)`` intrinsics of the crop.
        approx: an :class:`~kipode.approximations.Approximation` (default Eq. 6), or a spelling
            :func:`~kipode.approximations.parse_approximation` reads (``"independent"``, a tau, ...).
        interpolation: ``"bilinear"`` (of the log-probabilities) or ``"nearest"``.
        context: the crop's :class:`~kipode.approximations.CropContext` (default: the heatmaps,
            keypoints and ``K`` given).

    Returns:
        ``(*,)`` unnormalised log-likelihoods (nats), never ``-inf`` or NaN.

    Raises:
        ValueError: naming ``approx`` for a bad approximation, or a callable returning the wrong
            shape or a non-finite value.

    Example:
        >>> h = torch.full((2, 4, 4), -math.log(16.0))
        >>> kp = torch.tensor([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]])
        >>> K = torch.tensor([[100.0, 0.0, 1.5], [0.0, 100.0, 1.5], [0.0, 0.0, 1.0]])
        >>> R, t = torch.eye(3).expand(5, 3, 3), torch.tensor([0.0, 0.0, 1.0])
        >>> pose_log_likelihood(h, kp, R, t, K, approx="independent").shape
        torch.Size([5])
        >>> round(float(pose_log_likelihood(h, kp, torch.eye(3), t, K)), 4)  # coupled: the mean
        -2.7726
    """
    h = check_log_heatmaps(log_heatmaps)
    approx = parse_approximation(approx)
    per = per_keypoint_log_likelihood(h, keypoints, R, t, K, interpolation)  # (*, N)
    if context is None:
        context = CropContext(h, as_tensor(keypoints, "keypoints"), as_tensor(K, "K"))
    return check_output(approx(per, context), per.shape, approx.name).to(per.dtype)


# --------------------------------------------------------------------------- the SE(3) grid


def translation_offsets(steps: int = 11, extent: float = 0.010, *, dtype=None, device=None) -> torch.Tensor:
    """The offsets of the translation grid along one axis: ``steps`` values over ``[-extent/2, extent/2]``.

    The paper's grid is 11 x 11 over 10 mm x 10 mm: offsets -5, -4, ..., 5 mm. One step gives ``[0]``.

    Example:
        >>> translation_offsets(5, 0.004, dtype=torch.float64)
        tensor([-0.0020, -0.0010,  0.0000,  0.0010,  0.0020], dtype=torch.float64)
    """
    if not is_positive_int(steps):
        raise ValueError(f"translation_steps: must be a positive int, got {steps!r}")
    if not (isinstance(extent, (int, float, np.floating)) and math.isfinite(extent) and extent >= 0):
        raise ValueError(f"translation_extent: must be a finite number >= 0 (metres), got {extent!r}")
    dtype = torch.get_default_dtype() if dtype is None else dtype
    if steps == 1:
        return torch.zeros(1, dtype=dtype, device=device)
    off = torch.linspace(-extent / 2, extent / 2, int(steps), dtype=torch.float64)
    return off.to(dtype=dtype, device=device)


def translation_grid(t_est, steps: int = 11, extent: float = 0.010) -> torch.Tensor:
    """The ``steps x steps`` translations ``t_est + (dx, dy, 0)`` in the image plane, ``(steps**2, 3)``.

    Row ``l * steps + k`` has ``dy = offsets[l]``, ``dx = offsets[k]`` (the order used by
    :func:`grid_log_likelihood`).

    Example:
        >>> translation_grid(torch.tensor([0.0, 0.0, 1.0]), 3, 0.002)[:2]
        tensor([[-0.0010, -0.0010,  1.0000],
                [ 0.0000, -0.0010,  1.0000]])
    """
    t_est = as_tensor(t_est, "t_est")
    if not t_est.is_floating_point():
        t_est = t_est.to(torch.get_default_dtype())
    check_shape(t_est, (3,), "t_est")
    off = translation_offsets(steps, extent, dtype=t_est.dtype, device=t_est.device)
    dy, dx = torch.meshgrid(off, off, indexing="ij")
    d = torch.stack([dx, dy, torch.zeros_like(dx)], -1).reshape(-1, 3)
    return t_est + d


def grid_log_likelihood(log_heatmaps, keypoints, R, t_est, K, translation_steps: int = 11,
                        translation_extent: float = 0.010, approx: Approximation = COUPLED,
                        interpolation="bilinear", *, context: CropContext | None = None,
                        chunk_size: int | None = None, compile: bool | None = None) -> torch.Tensor:
    """``log sum_t exp(log p(R, t))`` over the image-plane translation grid, for each rotation.

    The translation grid is :func:`translation_grid` ``(t_est, translation_steps,
    translation_extent)``; ``log p`` is :func:`pose_log_likelihood`. Normalising these values
    over the rotation grid gives the rotation marginal of section 3.3 (see
    :mod:`kipode.distribution`). Equal, up to rounding, to
    ``torch.logsumexp(pose_log_likelihood(h, kp, R[..., None, :, :], translation_grid(t_est), K), -1)``
    but separable and chunked: memory stays bounded for millions of rotations.

    Args:
        log_heatmaps: ``(N, r, r)`` log-softmax heatmaps.
        keypoints: ``(N, 3)`` object-frame keypoints, metres.
        R: rotations ``(*, 3, 3)``.
        t_est: ``(3,)`` the estimated position (the grid's centre), metres; its depth must exceed
            the largest keypoint radius, so that no rotation puts a keypoint behind the camera.
        K: ``(3, 3)`` crop intrinsics.
        translation_steps: ``T``, grid points per axis (odd keeps ``t_est`` on the grid).
        translation_extent: the grid's side in metres (points at ``-extent/2 .. extent/2``).
        approx: an :class:`~kipode.approximations.Approximation` (default Eq. 6) or a spelling
            :func:`~kipode.approximations.parse_approximation` reads; its kernel for this crop runs
            in the engine (weights in the fused kernel, or a callable of the chunks' tables
            ``(m, T_y, T_x, N)``).
        interpolation: ``"bilinear"`` or ``"nearest"``.
        context: the crop's :class:`~kipode.approximations.CropContext` (default: the heatmaps,
            keypoints and ``K`` given).
        chunk_size: rotations per chunk (default: about 8 M look-ups a chunk compiled, 0.5 M eager).
        compile: run the chunk kernels under ``torch.compile`` (True), eagerly (False), or decide
            (None): the environment variable ``KIPODE_COMPILE`` (1 or 0) if set, else compile for
            calls of at least 4 M poses. The first compiled call of a process
            compiles (tens of seconds; inductor caches on disk); if compiling fails, a warning is
            given and the eager kernel is used. Results agree to float rounding. A callable
            approximation is compiled with the gathers once per callable (a few per process).

    Returns:
        ``(*,)`` unnormalised log-likelihoods, in the heatmaps' dtype (promoted with ``R``'s).

    Example:
        >>> h = torch.full((2, 4, 4), -math.log(16.0))
        >>> kp = torch.tensor([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]])
        >>> K = torch.tensor([[100.0, 0.0, 1.5], [0.0, 100.0, 1.5], [0.0, 0.0, 1.0]])
        >>> g = grid_log_likelihood(h, kp, torch.eye(3), torch.tensor([0.0, 0.0, 1.0]), K, 3, 0.002)
        >>> round(float(g), 4), round(-math.log(16.0) + math.log(9.0), 4)  # 9 translations, uniform
        (-0.5754, -0.5754)
    """
    interpolation = _check_interpolation(interpolation)
    if chunk_size is not None and not is_positive_int(chunk_size):
        raise ValueError(f"chunk_size: must be a positive int, got {chunk_size!r}")
    h = check_log_heatmaps(log_heatmaps)
    n, r = h.shape[0], h.shape[-1]
    approx = parse_approximation(approx)
    R = as_tensor(R, "R")
    check_shape(R, ("*", 3, 3), "R")
    dtype = torch.promote_types(h.dtype, R.dtype) if R.is_floating_point() else h.dtype
    R = R.to(dtype=dtype, device=h.device)
    check_finite(R, "R")
    t_est = as_tensor(t_est, "t_est", dtype=dtype, device=h.device)
    check_shape(t_est, (3,), "t_est")
    check_finite(t_est, "t_est")
    kp = _keypoints(keypoints, n, dtype, h.device)
    K = _intrinsics(K, dtype, h.device)
    off = translation_offsets(translation_steps, translation_extent, dtype=dtype, device=h.device)
    radius = float(kp.norm(dim=-1).max())
    if float(t_est[2]) <= radius:
        raise ValueError(f"t_est: depth {float(t_est[2]):.4g} m must exceed the largest keypoint radius "
                         f"{radius:.4g} m, or some rotations put keypoints at or behind the camera")
    Rf, batch = flatten_batch_dims(R, end_dim=-3)
    B, T = Rf.shape[0], off.shape[0]
    if B == 0:
        return torch.zeros(batch, dtype=dtype, device=h.device)
    if float(K[0, 1]) != 0.0:  # skew mixes the axes: no separability, evaluate every pose
        tg = translation_grid(t_est, translation_steps, translation_extent)
        out = [torch.logsumexp(pose_log_likelihood(h, kp, Rc[:, None], tg, K, approx, interpolation,
                                                   context=context), -1)
               for Rc in Rf.split(max(1, (1 << 20) // (n * T * T)))]
        return unflatten_batch_dims(torch.cat(out), batch)

    tables = lookup_tables(h, out_of_crop_floor(h), dtype)
    geo = (kp, t_est, off, K[0, 0], K[1, 1], K[0, 2], K[1, 2])  # 0-d tensors: new values never recompile
    kernel = approx.kernel(context if context is not None else CropContext(h, kp, K))
    if isinstance(kernel, torch.Tensor):  # weights (0-d or (N,)): the fused kernels
        combine, check = kernel.to(dtype=dtype, device=h.device), None
    else:  # a callable of the table (m, T_y, T_x, N) -> (m, T_y, T_x)
        combine = kernel

        def check(value, table_shape):
            check_output(value, table_shape, approx.name)

    out = grid_logsumexp(Rf, geo, tables, combine, r, interpolation == "bilinear", chunk_size=chunk_size,
                         compile=compile, check=check)
    return unflatten_batch_dims(out, batch)
