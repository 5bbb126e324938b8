"""The unnormalised log-likelihood of poses from keypoint heatmaps (Eq. 3, 4 and 6).

Eq. 3 says a pose ``theta = (R, t)`` is as likely as the configuration ``k_theta`` of its
projected keypoints: ``p(theta | I) = p(k_theta | I)``. The network gives only the marginals
``p(k_i | I)`` (one log-softmax heatmap per keypoint), so the joint is approximated by

* Eq. 4, independence:  ``log p = sum_i log p(k_theta,i | I)``  (``approx="independent"``, tau = 1);
* Eq. 6, strong coupling: ``log p = (1/N) sum_i log p(k_theta,i | I)`` (``approx="coupled"``, tau = N),
  the conservative choice of the paper;
* any ``tau > 0`` in between (a float ``approx``): ``log p = (1/tau) sum_i log p(k_theta,i | I)``;
* any callable (:class:`Approximation`): it maps the per-keypoint table ``(..., N)`` of
  ``log p(k_theta,i | I)`` to the pose's log-likelihood ``(...)``. :func:`robust` is one, built in:
  a mixture of each heatmap with a uniform outlier density, so that no single keypoint can veto a
  pose. (The calibrated tau, fitted on validation crops, is :func:`kipode.calibration.fit_tau`.)

:func:`parse_approx` is the one reader of approximations: ``"coupled"``, ``"independent"``,
``"robust"``, a number tau, ``"tau=8"`` or a callable.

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
:mod:`kipode._kernels`; nothing there changes a result beyond float rounding. A callable
approximation gets the gathered table ``(m, T_y, T_x, N)`` of each chunk in place of the built-in
``sum * (1/tau)``; under ``torch.compile`` its stage is compiled with it (falling back to the
eager gathers, with a warning, when it cannot be traced).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Protocol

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
from kipode.camera import check_intrinsics

__all__ = [
    "MIN_LOG_PROB",
    "APPROXIMATIONS",
    "INTERPOLATIONS",
    "CALLABLE_NAMES",
    "Approximation",
    "Robust",
    "robust",
    "parse_approx",
    "approx_label",
    "approx_tau",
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
#: The named approximations of the joint and their tau (``N`` is the number of keypoints).
APPROXIMATIONS = ("coupled", "independent")
#: Names :func:`parse_approx` reads as callables: ``"robust"`` is ``robust()``.
CALLABLE_NAMES = ("robust",)
#: The heatmap look-ups.
INTERPOLATIONS = ("bilinear", "nearest")

_NORMALISATION_ATOL = 1e-3  # |logsumexp - 0| allowed per channel (float32 log_softmax is ~1e-6)


# --------------------------------------------------------------------------- approximations


class Approximation(Protocol):
    """The contract of a callable ``approx``: per-keypoint log-likelihoods to the pose's log-likelihood.

    ``approx(log_p)`` gets ``log_p`` ``(..., N)``, the table of ``log p(k_theta,i | I)`` (one row
    of ``N`` keypoints per pose, any batch dims in front) and returns the unnormalised
    log-likelihood ``(...)`` of each pose, in nats. The built-ins are ``log_p.sum(-1) / tau``.

    Rules the engine relies on (and checks where it can):

    * **shape**: the result has the table's shape without its last dim (checked: ``ValueError``
      naming ``approx``);
    * **finite**: a floating tensor without NaN or +-inf (checked: ``ValueError`` naming
      ``approx``); every entry of ``log_p`` is finite and at least the out-of-crop floor;
    * **row-wise**: a pose's value depends on its own row only, and the result is the same
      whatever the batch shape: the engine evaluates chunks of poses, e.g. ``(m, T_y, T_x, N)``
      for ``m`` rotations times the ``T x T`` translation grid, in no particular order;
    * **torch only**: written with torch operations, it runs under ``torch.compile`` with the
      engine's gathers when the engine compiles; one that cannot be traced (NumPy, ``.item()``,
      prints) runs eagerly, after one warning. No gradients flow through the grid path.

    Two optional attributes: ``name`` (a string; labels in tables and JSON, else ``__name__``) and
    ``for_crop(r)``, returning the approximation to use on heatmaps of side ``r`` pixels (the
    engine calls it once per call, with the heatmaps' side; :class:`Robust` needs it for its
    uniform density ``1 / r**2``).

    Example:
        >>> def coupled_by_hand(log_p):  # Eq. 6, written out
        ...     return log_p.mean(-1)
        >>> h = torch.full((2, 4, 4), -math.log(16.0))
        >>> kp = torch.tensor([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]])
        >>> K = torch.tensor([[100.0, 0.0, 1.5], [0.0, 100.0, 1.5], [0.0, 0.0, 1.0]])
        >>> t = torch.tensor([0.0, 0.0, 1.0])
        >>> float(pose_log_likelihood(h, kp, torch.eye(3), t, K, approx=coupled_by_hand)) == float(
        ...     pose_log_likelihood(h, kp, torch.eye(3), t, K, approx="coupled"))
        True
    """

    def __call__(self, log_p: torch.Tensor, /) -> torch.Tensor:
        ...


@dataclass(frozen=True)
class Robust:
    """The robust approximation: each heatmap mixed with a uniform outlier density, then the tau mean.

    ``log p = (1/tau) sum_i log((1 - eps) p(k_theta,i | I) + eps / r**2)``, with ``tau = N``
    (the coupled mean of Eq. 6) unless given. Make one with :func:`robust` (``"robust"`` in
    :func:`parse_approx` and on the command line is ``robust()``).

    Assumptions. With probability ``1 - eps`` a keypoint's heatmap is right; with probability
    ``eps`` it is an outlier (occluded, or confidently wrong) and says nothing: the keypoint's
    projection is then uniform over the ``r x r`` crop, whatever the pose; outliers are
    independent of each other and of the pose.

    Where it helps: occlusion and heatmaps that are confidently wrong. One keypoint far from its
    heatmap's mass costs at most ``-log(eps / r**2) / tau`` (0.66 nats at eps = 0.1, r = 64,
    tau = 16) instead of up to ``-MIN_LOG_PROB / tau`` (6.25 nats): it cannot veto the true pose
    alone. Where it hurts: the floor caps how sharp the distribution can be. A pose with every
    keypoint off still keeps ``log(eps / r**2)`` per keypoint, so on a dense grid the many cells
    far from the mode share a floor of mass; on clean heatmaps (the oracles) that lowers meanLL
    and widens the spread, more so for large ``eps``.

    Attributes:
        eps: the outlier probability, in ``(0, 1)`` (default 0.1).
        r: the crop side in pixels (the uniform density is ``1 / r**2`` per pixel), or ``None``
            until the engine binds it with :meth:`for_crop` (the heatmaps' own side).
        tau: the divisor of the summed terms; ``None`` is ``N`` (the coupled mean).

    Example:
        >>> log_p = torch.tensor([[-5.0, -5.0], [-5.0, -100.0]])  # 2 poses, 2 keypoints; one far off
        >>> rb = robust(0.1, r=64)
        >>> rb.name, rb(log_p).round(decimals=3), log_p.mean(-1)  # robust, then coupled (Eq. 6)
        ('robust', tensor([-5.1010, -7.8610]), tensor([ -5.0000, -52.5000]))
    """

    eps: float = 0.1
    r: int | None = None
    tau: float | None = None

    def __post_init__(self):
        eps = self.eps
        if isinstance(eps, bool) or not isinstance(eps, (int, float, np.floating)) or not 0.0 < eps < 1.0:
            raise ValueError(f"approx: robust eps must be a probability in (0, 1), got {eps!r}")
        if self.r is not None and not (is_positive_int(self.r) and self.r >= 2):
            raise ValueError(f"approx: robust r must be the crop side (an int >= 2 pixels), got {self.r!r}")
        if self.tau is not None:
            tau = parse_approx(self.tau)  # a positive finite number, or the same error as any tau
            if not isinstance(tau, float):
                raise ValueError(f"approx: robust tau must be a positive number, got {self.tau!r}")
            object.__setattr__(self, "tau", tau)
        object.__setattr__(self, "eps", float(eps))

    @property
    def name(self) -> str:
        """``"robust"`` for the defaults, else ``"robust(eps=0.05)"`` and so on (no ``r``: the crop's)."""
        args = ([] if self.eps == 0.1 else [f"eps={self.eps:g}"]) + \
            ([] if self.tau is None else [f"tau={float(self.tau):g}"])
        return "robust" + (f"({', '.join(args)})" if args else "")

    def for_crop(self, r: int) -> Robust:
        """This approximation on heatmaps of side ``r``: ``r`` filled in unless it was given."""
        return self if self.r is not None else replace(self, r=int(r))

    def __call__(self, log_p: torch.Tensor, /) -> torch.Tensor:
        if self.r is None:
            raise ValueError("approx: robust needs the crop side r for its uniform density: pass "
                             "robust(r=...) or let the engine bind it (it calls for_crop(r))")
        log_keep = math.log1p(-self.eps)
        log_out = math.log(self.eps) - 2.0 * math.log(self.r)  # log(eps / r^2), per pixel
        # log((1 - eps) p + eps / r^2) = log_out + softplus(log(1 - eps) + log p - log_out): no overflow
        mixed = log_out + torch.nn.functional.softplus(log_p + (log_keep - log_out))
        tau = log_p.shape[-1] if self.tau is None else float(self.tau)
        return mixed.sum(-1) * (1.0 / tau)


def robust(eps: float = 0.1, *, r: int | None = None, tau: float | None = None) -> Robust:
    """The robust approximation (:class:`Robust`): heatmaps mixed with a uniform outlier density.

    Args:
        eps: the outlier probability of each keypoint, in ``(0, 1)``.
        r: the crop side in pixels; ``None`` (the default): the side of the heatmaps it scores.
        tau: the divisor of the summed terms; ``None``: ``N``, the coupled mean of Eq. 6.

    Returns:
        A callable :class:`Approximation`, ``approx=robust(...)`` everywhere an ``approx`` is read.

    Example:
        >>> robust().name, robust(0.05).name, robust(tau=8).name
        ('robust', 'robust(eps=0.05)', 'robust(tau=8)')
    """
    return Robust(eps, r, tau)


def parse_approx(value) -> str | float | Approximation:
    """Read an approximation: ``"coupled"`` (Eq. 6), ``"independent"`` (Eq. 4), a tau > 0 or a callable.

    The one parser of approximations in kipode: a number, or a string holding one (``"4"``,
    ``"tau=4"``), is a tau; ``"robust"`` is :func:`robust` ``()``; a callable (an
    :class:`Approximation`) is returned as it is; the names are case-insensitive.

    Raises:
        ValueError: naming ``approx`` for anything else (an unknown name, a tau <= 0, NaN, a bool,
            an object that is not callable); ``"calibrated"`` says where its tau comes from.

    Example:
        >>> parse_approx("coupled"), parse_approx("4"), parse_approx("tau=8"), parse_approx(2.5)
        ('coupled', 4.0, 8.0, 2.5)
        >>> parse_approx("robust")
        Robust(eps=0.1, r=None, tau=None)
    """
    expected = (f"one of {APPROXIMATIONS + CALLABLE_NAMES}, a positive number tau, 'tau=<number>' or a "
                "callable mapping the per-keypoint table (..., N) to (...)")
    if isinstance(value, str):
        text = value.strip().lower()
        if text in APPROXIMATIONS:
            return text
        if text == "robust":
            return robust()
        if text == "calibrated":
            raise ValueError("approx: 'calibrated' is a tau fitted on validation crops: pass the tau of "
                             "kipode.calibration.fit_tau(validation_cases), or use "
                             "kipode.evaluate.compare_approximations(..., calibration_cases=...) or the "
                             "command line's --approx calibrated, which fit it for you")
        try:
            value = float(text.removeprefix("tau=").removeprefix("tau"))
        except ValueError as err:
            raise ValueError(f"approx: expected {expected}, got {value!r}") from err
    if callable(value) and not isinstance(value, type):
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"approx: expected {expected}, got {type(value).__name__} {value!r}")
    tau = float(value)
    if not (math.isfinite(tau) and tau > 0):
        raise ValueError(f"approx: tau must be a positive finite number (1 = independent, N = coupled), "
                         f"got {value!r}")
    return tau


def approx_label(approx) -> str:
    """A short name of an approximation for tables and legends (a callable's ``name`` or ``__name__``).

    Example:
        >>> approx_label("coupled"), approx_label(4), approx_label("tau=2.5"), approx_label("robust")
        ('coupled', 'tau=4', 'tau=2.5', 'robust')
    """
    approx = parse_approx(approx)
    if callable(approx):
        name = getattr(approx, "name", None)
        if not isinstance(name, str) or not name:
            name = getattr(approx, "__name__", None) or type(approx).__name__
        return str(name)
    return approx if isinstance(approx, str) else f"tau={approx:g}"


def approx_tau(approx, n_keypoints: int) -> float:
    """The tau of an approximation: ``"coupled"`` is ``N`` (Eq. 6), ``"independent"`` is 1 (Eq. 4).

    Args:
        approx: a name or a tau (:func:`parse_approx`); a callable has no tau (``ValueError``).
        n_keypoints: ``N``.

    Returns:
        tau, the divisor of the summed per-keypoint log-likelihoods.

    Example:
        >>> approx_tau("coupled", 16), approx_tau("independent", 16), approx_tau("tau=4", 16)
        (16.0, 1.0, 4.0)
    """
    approx = parse_approx(approx)
    if callable(approx):
        raise ValueError(f"approx: the callable {approx_label(approx)!r} has no tau (only the named "
                         "approximations and numbers have one)")
    if approx == "coupled":
        return float(n_keypoints)
    if approx == "independent":
        return 1.0
    return approx


def _for_crop(approx, r: int):
    """A parsed callable bound to heatmaps of side ``r`` (its ``for_crop``, when it has one)."""
    bind = getattr(approx, "for_crop", None)
    return bind(r) if callable(bind) else approx


def _check_output(value, table_shape, approx) -> torch.Tensor:
    """Check what a callable approximation returned for a table ``table_shape`` ``(..., N)``."""
    want = tuple(table_shape[:-1])
    name = approx_label(approx)
    if not isinstance(value, torch.Tensor):
        raise ValueError(f"approx: the callable {name!r} returned {type(value).__name__}; expected a "
                         f"floating torch tensor of shape {want}")
    if tuple(value.shape) != want:
        raise ValueError(f"approx: the callable {name!r} mapped a table of shape {tuple(table_shape)} to "
                         f"shape {tuple(value.shape)}; expected {want} (the table's shape without its "
                         "last, keypoint, dim)")
    if not value.is_floating_point():
        raise ValueError(f"approx: the callable {name!r} returned {value.dtype}; expected a floating tensor")
    bad = ~torch.isfinite(value)
    if bool(bad.any()):
        raise ValueError(f"approx: the callable {name!r} returned {int(torch.isnan(value).sum())} NaN and "
                         f"{int(torch.isinf(value).sum())} infinite values; a pose's log-likelihood must "
                         "be finite")
    return value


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


def pose_log_likelihood(log_heatmaps, keypoints, R, t, K, approx="coupled",
                        interpolation="bilinear") -> torch.Tensor:
    """The unnormalised log-likelihood of poses: ``(1/tau) sum_i log p(k_theta,i | I)`` (Eq. 4, 6).

    Args:
        log_heatmaps: ``(N, r, r)`` log-softmax heatmaps, ``[i, v, u]``.
        keypoints: ``(N, 3)`` object-frame keypoints, metres.
        R: rotations ``cam_R_obj`` ``(*, 3, 3)``.
        t: translations ``cam_t_obj`` ``(*, 3)``, metres; batch dims broadcast against ``R``'s.
        K: ``(3, 3)`` intrinsics of the crop.
        approx: ``"coupled"`` (Eq. 6, tau = N), ``"independent"`` (Eq. 4, tau = 1), a float tau > 0,
            ``"robust"`` or any callable :class:`Approximation` (:func:`parse_approx`).
        interpolation: ``"bilinear"`` (of the log-probabilities) or ``"nearest"``.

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
    spec = parse_approx(approx)
    per = per_keypoint_log_likelihood(h, keypoints, R, t, K, interpolation)  # (*, N)
    if callable(spec):
        fn = _for_crop(spec, h.shape[-1])
        return _check_output(fn(per), per.shape, fn).to(per.dtype)
    return per.sum(-1) / approx_tau(spec, h.shape[0])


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
                        translation_extent: float = 0.010, approx="coupled", interpolation="bilinear", *,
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
        approx: ``"coupled"``, ``"independent"``, a float tau, ``"robust"`` or a callable
            :class:`Approximation`; a callable gets the chunks' tables ``(m, T_y, T_x, N)``.
        interpolation: ``"bilinear"`` or ``"nearest"``.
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
    spec = parse_approx(approx)
    fn = _for_crop(spec, r) if callable(spec) else None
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
        out = [torch.logsumexp(pose_log_likelihood(h, kp, Rc[:, None], tg, K, spec, interpolation), -1)
               for Rc in Rf.split(max(1, (1 << 20) // (n * T * T)))]
        return unflatten_batch_dims(torch.cat(out), batch)

    tables = lookup_tables(h, out_of_crop_floor(h), dtype)
    geo = (kp, t_est, off, K[0, 0], K[1, 1], K[0, 2], K[1, 2])  # 0-d tensors: new values never recompile
    if fn is None:  # the built-ins: the fused kernels with a 0-d 1 / tau
        combine = torch.tensor(1.0 / approx_tau(spec, n), dtype=dtype, device=h.device)
        check = None
    else:
        combine = fn

        def check(value, table_shape):
            _check_output(value, table_shape, fn)

    out = grid_logsumexp(Rf, geo, tables, combine, r, interpolation == "bilinear", chunk_size=chunk_size,
                         compile=compile, check=check)
    return unflatten_batch_dims(out, batch)
