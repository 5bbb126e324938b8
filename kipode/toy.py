"""A toy world small enough to integrate exactly: a planar object spinning about a pin.

The scheme. The pose ``theta`` is a single angle (radians, on the circle ``[-pi, pi)``).
The object carries ``N`` keypoints ``K_i`` (pixels, relative to the pin, shape ``(N, 2)``)
and the camera looks at it face-on, so projecting a keypoint is rotating it::

    k_theta_i = c + R(theta) @ K_i,    R(theta) = [[cos, -sin], [sin, cos]]

with ``c`` the pin's position in the image and ``R`` acting on ``(u, v)`` (``v`` points down,
so a positive angle turns the object clockwise on the screen). One keypoint off the pin
already fixes the angle; ``N`` keypoints over-determine it, as four or more keypoints fix a
3-D pose in the paper.

The "image" ``I`` fixes two things:

- the pose distribution ``p(theta | I)``, a mixture of von Mises densities
  ``sum_j w_j exp(kappa_j cos(theta - mu_j)) / (2 pi I0(kappa_j))`` (``I0`` is the modified
  Bessel function; a von Mises of concentration ``kappa`` is close to a Gaussian of standard
  deviation ``1 / sqrt(kappa)`` radians when ``kappa`` is large);
- the keypoint noise ``sigma`` (pixels): a configuration is ``k = k_theta + sigma * eps``
  with ``eps`` standard normal in ``R^(2N)``, the toy counterpart of the Gaussian blur of the
  paper's training heatmaps.

So the joint keypoint distribution is ``p(k | I) = int p(theta | I) N(k; k_theta, sigma^2) dtheta``
and its marginals ``p(k_i | I)`` are the heatmaps. A rotation keeps distances, so every such
integral reduces to ``int exp(Re(z e^{i theta})) dtheta = 2 pi I0(|z|)``: :func:`joint_log_density`,
:func:`marginal_log_density` and :func:`posterior_log_density` are closed forms (Bessel
functions), and :func:`joint_log_density_quadrature` computes the same integral numerically on
an angle grid, to check them. A fine grid of angles (:func:`angle_grid`) then makes every pose
integral a sum: the approximations of Eq. 4 and Eq. 6 (:func:`tau_combine`), their
normalisation (:func:`normalise_log_density`) and their scores (:func:`expected_log_likelihood`,
:func:`kl_divergence`, :func:`total_variation`, :func:`coverage`) are exact up to the grid.

Units and conventions: densities are natural logs, w.r.t. ``dtheta`` (radians) for poses, pixel
area for one keypoint, ``d^(2N) k`` for a configuration. Grid functions take values on
``angle_grid(m)`` along the last dimension and accept any batch dimensions in front. Everything
is computed in the world's dtype (float64 by default); inputs are converted to it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from kipode._checks import as_tensor, check_finite, check_shape

__all__ = [
    "ToyWorld",
    "make_world",
    "keypoints_at",
    "pose_log_density",
    "von_mises_mixture_log_density",
    "sample_poses",
    "sample_keypoints",
    "joint_log_density",
    "joint_log_density_quadrature",
    "marginal_log_density",
    "log_heatmaps",
    "posterior_log_density",
    "eq3_log_constant",
    "quadrature_size",
    "angle_grid",
    "normalise_log_density",
    "blur_log_density",
    "tau_combine",
    "expected_log_likelihood",
    "kl_divergence",
    "total_variation",
    "coverage",
    "gaussian_tau_star",
]

_LOG_2PI = math.log(2.0 * math.pi)


def _as_float(x, name: str, dtype: torch.dtype | None = None) -> torch.Tensor:
    """A floating tensor from ``x``; Python numbers and lists become ``dtype`` (default float64) directly.

    (``as_tensor`` rounds Python floats through torch's default float32 first, which would cost
    this module its float64 precision: ``math.pi / 2`` must stay exact to 1e-16.)
    """
    if isinstance(x, (torch.Tensor, np.ndarray)):
        t = as_tensor(x, name, dtype=dtype)
    else:
        try:
            t = torch.as_tensor(x, dtype=torch.float64 if dtype is None else dtype)
        except (TypeError, ValueError, RuntimeError) as err:
            raise TypeError(f"{name}: expected a tensor, array or number, got {type(x).__name__}") from err
    return t if t.is_floating_point() else t.to(torch.float64)


def _log_i0(x: torch.Tensor) -> torch.Tensor:
    """log I0(x) for x >= 0, stable for large x (I0 grows like e^x)."""
    return torch.log(torch.special.i0e(x)) + x


@dataclass(frozen=True, eq=False)
class ToyWorld:
    """A planar object on a pin, its pose distribution and its keypoint noise (see the module doc).

    Build one with :func:`make_world`; the fields are checked on construction, so
    ``dataclasses.replace(world, sigma=0.5)`` gives a valid variant.

    Attributes:
        keypoints: ``K_i``, object-frame keypoints in pixels relative to the pin, shape ``(N, 2)``.
        centre: ``c``, the pin's position ``(u, v)`` in the image, pixels, shape ``(2,)``.
        sigma: keypoint noise standard deviation in pixels, > 0.
        means: von Mises means ``mu_j`` of ``p(theta | I)``, radians, shape ``(J,)``.
        kappas: von Mises concentrations ``kappa_j >= 0``, shape ``(J,)``.
        weights: mixture weights ``w_j > 0`` summing to 1, shape ``(J,)``.
        image_size: side of the square image in pixels (pixel centres at ``0 .. image_size - 1``).
    """

    keypoints: torch.Tensor
    centre: torch.Tensor
    sigma: float
    means: torch.Tensor
    kappas: torch.Tensor
    weights: torch.Tensor
    image_size: int

    def __post_init__(self):
        kp = _as_float(self.keypoints, "keypoints")
        check_shape(kp, (None, 2), "keypoints")
        check_finite(kp, "keypoints")
        if kp.shape[0] < 1:
            raise ValueError("keypoints: need at least one keypoint, got shape (0, 2)")
        if bool((kp.norm(dim=-1) == 0).any()):
            raise ValueError("keypoints: a keypoint on the pin (at (0, 0)) does not move with the pose")
        dt = kp.dtype
        centre = _as_float(self.centre, "centre", dt)
        check_shape(centre, (2,), "centre")
        check_finite(centre, "centre")
        if not (isinstance(self.sigma, (int, float)) and math.isfinite(self.sigma) and self.sigma > 0):
            raise ValueError(f"sigma: must be a positive number of pixels, got {self.sigma!r}")
        means = _as_float(self.means, "means", dt).reshape(-1)
        kappas = _as_float(self.kappas, "kappas", dt).reshape(-1)
        weights = _as_float(self.weights, "weights", dt).reshape(-1)
        for name, x in (("means", means), ("kappas", kappas), ("weights", weights)):
            check_finite(x, name)
        if not (means.shape == kappas.shape == weights.shape) or means.numel() == 0:
            raise ValueError(f"means, kappas, weights: need the same non-zero length, got "
                             f"{means.numel()}, {kappas.numel()}, {weights.numel()}")
        if bool((kappas < 0).any()):
            raise ValueError("kappas: concentrations must be >= 0 (0 is the uniform distribution)")
        if bool((weights <= 0).any()) or abs(float(weights.sum()) - 1.0) > 1e-9:
            raise ValueError(f"weights: must be positive and sum to 1, got sum {float(weights.sum()):.6g}")
        if not isinstance(self.image_size, int) or self.image_size < 2:
            raise ValueError(f"image_size: must be an int >= 2 (pixels), got {self.image_size!r}")
        for name, value in (("keypoints", kp), ("centre", centre), ("means", means),
                            ("kappas", kappas), ("weights", weights), ("sigma", float(self.sigma))):
            object.__setattr__(self, name, value)

    @property
    def n_keypoints(self) -> int:
        """``N``, the number of keypoints."""
        return int(self.keypoints.shape[0])

    @property
    def dtype(self) -> torch.dtype:
        """The dtype every function computes in."""
        return self.keypoints.dtype

    @property
    def radii(self) -> torch.Tensor:
        """``r_i = |K_i|``, each keypoint's distance from the pin in pixels, shape ``(N,)``."""
        return self.keypoints.norm(dim=-1)

    @property
    def rho(self) -> float:
        """``rho = sqrt(sum_i r_i^2)``: how far the whole configuration moves per radian, pixels."""
        return float(self.keypoints.square().sum().sqrt())


def make_world(
    n_keypoints: int = 6,
    *,
    radius: float = 10.0,
    sigma: float = 1.0,
    means: Sequence[float] = (0.0,),
    kappas: Sequence[float] = (100.0,),
    weights: Sequence[float] | None = None,
    image_size: int = 32,
    seed: int = 0,
    dtype: torch.dtype = torch.float64,
) -> ToyWorld:
    """A toy world with ``n_keypoints`` keypoints placed around the pin at a seeded random layout.

    Keypoint ``i`` sits at angle ``2 pi i / N`` plus a random offset of up to a third of the
    spacing, at a random distance in ``[radius / 2, radius]``; the pin is the image centre.
    The same ``seed`` gives the same layout whatever the other arguments.

    Args:
        n_keypoints: ``N >= 1``.
        radius: the largest keypoint distance from the pin, pixels.
        sigma: keypoint noise standard deviation, pixels.
        means: von Mises means of ``p(theta | I)``, radians.
        kappas: von Mises concentrations (``1 / kappa`` is about the variance in rad^2).
        weights: mixture weights, positive; normalised to sum 1. Default: equal.
        image_size: image side in pixels.
        seed: seed of the keypoint layout.
        dtype: floating dtype of the world.

    Returns:
        A :class:`ToyWorld`.

    Raises:
        ValueError: for a non-positive count, radius or sigma, or when the keypoints (plus
            3 sigma) would leave the image.

    Example:
        >>> w = make_world(4, radius=8.0, sigma=0.5, kappas=(25.0,))
        >>> w.n_keypoints, round(w.rho, 3), tuple(w.centre.tolist())
        (4, 12.086, (15.5, 15.5))
    """
    if not isinstance(n_keypoints, int) or n_keypoints < 1:
        raise ValueError(f"n_keypoints: must be a positive int, got {n_keypoints!r}")
    if not (math.isfinite(radius) and radius > 0):
        raise ValueError(f"radius: must be a positive number of pixels, got {radius!r}")
    if not isinstance(image_size, int) or image_size < 2:
        raise ValueError(f"image_size: must be an int >= 2 (pixels), got {image_size!r}")
    if radius + 3.0 * sigma > (image_size - 1) / 2.0:
        need = 2 * (radius + 3 * sigma) + 1
        raise ValueError(f"radius: keypoints up to {radius} px from the pin plus 3 sigma = {3 * sigma} px "
                         f"leave the {image_size} px image; use image_size > {need:.0f}")
    g = torch.Generator().manual_seed(seed)
    n = n_keypoints
    spacing = 2.0 * math.pi / n
    jitter = (torch.rand(n, generator=g, dtype=dtype) - 0.5) * spacing / 1.5  # up to a third of the spacing
    ang = torch.arange(n, dtype=dtype) * spacing + jitter
    rad = radius * (0.5 + 0.5 * torch.rand(n, generator=g, dtype=dtype))
    keypoints = torch.stack([rad * torch.cos(ang), rad * torch.sin(ang)], dim=-1)  # (N, 2)
    means_t = torch.as_tensor(list(means), dtype=dtype)
    w = torch.ones_like(means_t) if weights is None else torch.as_tensor(list(weights), dtype=dtype)
    if w.numel() > 0 and bool((w <= 0).any()):
        raise ValueError("weights: must all be positive")
    half = (image_size - 1) / 2.0
    return ToyWorld(
        keypoints=keypoints,
        centre=torch.tensor([half, half], dtype=dtype),
        sigma=float(sigma),
        means=means_t,
        kappas=torch.as_tensor(list(kappas), dtype=dtype),
        weights=w / w.sum(),
        image_size=image_size,
    )


def _angles(angles, world: ToyWorld) -> torch.Tensor:
    a = _as_float(angles, "angles", world.dtype)
    check_finite(a, "angles")
    return a


def _configs(k, world: ToyWorld, name: str = "k") -> torch.Tensor:
    k = _as_float(k, name, world.dtype)
    check_shape(k, ("*", world.n_keypoints, 2), name)
    check_finite(k, name)
    return k


def keypoints_at(world: ToyWorld, angles) -> torch.Tensor:
    """``k_theta``: where the keypoints project for the poses ``angles``.

    Args:
        world: the toy world.
        angles: poses ``theta`` in radians, shape ``(*,)``.

    Returns:
        Keypoint pixel coordinates ``(u, v)``, shape ``(*, N, 2)``.

    Example:
        >>> w = make_world(2, radius=4.0, image_size=16)
        >>> torch.allclose(keypoints_at(w, math.pi) - w.centre, -w.keypoints)
        True
    """
    a = _angles(angles, world)
    c, s = torch.cos(a)[..., None], torch.sin(a)[..., None]  # (*, 1)
    Ku, Kv = world.keypoints[:, 0], world.keypoints[:, 1]  # (N,)
    u = c * Ku - s * Kv + world.centre[0]
    v = s * Ku + c * Kv + world.centre[1]
    return torch.stack([u, v], dim=-1)  # (*, N, 2)


def von_mises_mixture_log_density(angles, means, kappas, weights) -> torch.Tensor:
    """log of ``sum_j w_j exp(kappa_j cos(theta - mu_j)) / (2 pi I0(kappa_j))`` w.r.t. ``dtheta``.

    Args:
        angles: ``theta`` in radians, shape ``(*,)``.
        means, kappas, weights: the mixture's ``mu_j`` (radians), ``kappa_j >= 0`` and
            ``w_j`` (summing to 1), each of shape ``(J,)``.

    Returns:
        Log density, shape ``(*,)``, in the dtype of ``angles`` (float64 for Python floats).

    Example:
        >>> round(float(von_mises_mixture_log_density(0.3, [0.0], [0.0], [1.0])), 4)  # -log(2 pi)
        -1.8379
    """
    a = _as_float(angles, "angles")
    mu = _as_float(means, "means", a.dtype).reshape(-1)
    ka = _as_float(kappas, "kappas", a.dtype).reshape(-1)
    w = _as_float(weights, "weights", a.dtype).reshape(-1)
    if not (mu.shape == ka.shape == w.shape):
        raise ValueError(f"means, kappas, weights: need the same length, got {mu.numel()}, {ka.numel()}, "
                         f"{w.numel()}")
    if bool((ka < 0).any()) or bool((w <= 0).any()):
        raise ValueError("kappas must be >= 0 and weights > 0")
    # exp(kappa cos - kappa) / i0e(kappa) == exp(kappa cos) / I0(kappa), without overflow.
    terms = torch.log(w) + ka * (torch.cos(a[..., None] - mu) - 1.0) - torch.log(torch.special.i0e(ka))
    return torch.logsumexp(terms, dim=-1) - _LOG_2PI


def pose_log_density(world: ToyWorld, angles) -> torch.Tensor:
    """``log p(theta | I)``: the world's pose distribution, w.r.t. ``dtheta`` (radians).

    Args:
        world: the toy world.
        angles: poses in radians, shape ``(*,)``.

    Returns:
        Log density, shape ``(*,)``.
    """
    a = _angles(angles, world)
    return von_mises_mixture_log_density(a, world.means, world.kappas, world.weights)


def _sample_von_mises(mu: torch.Tensor, kappa: torch.Tensor, g: torch.Generator | None) -> torch.Tensor:
    """One draw per entry of ``mu``/``kappa`` (shape (n,)) by Best and Fisher's (1979) rejection."""
    n = mu.shape[0]
    out = torch.empty_like(mu)
    todo = torch.arange(n)
    uniform = kappa < 1e-8  # the algorithm divides by kappa; kappa ~ 0 is the uniform distribution
    if bool(uniform.any()):
        idx = todo[uniform]
        out[idx] = (torch.rand(idx.numel(), generator=g, dtype=mu.dtype) * 2.0 - 1.0) * math.pi
        todo = todo[~uniform]
    while todo.numel() > 0:
        k = kappa[todo]
        a = 1.0 + torch.sqrt(1.0 + 4.0 * k * k)
        b = (a - torch.sqrt(2.0 * a)) / (2.0 * k)
        r = (1.0 + b * b) / (2.0 * b)
        u1, u2, u3 = torch.rand(3, todo.numel(), generator=g, dtype=mu.dtype)
        z = torch.cos(math.pi * u1)
        f = (1.0 + r * z) / (r + z)
        c = k * (r - f)
        accept = (c * (2.0 - c) - u2 > 0) | (torch.log(c / u2) + 1.0 - c >= 0)
        sign = torch.where(u3 > 0.5, 1.0, -1.0).to(mu.dtype)
        # clamp: f can round a hair past 1 for very large kappa
        theta = mu[todo] + sign * torch.arccos(f.clamp(-1.0, 1.0))
        done = todo[accept]
        out[done] = torch.remainder(theta[accept] + math.pi, 2.0 * math.pi) - math.pi
        todo = todo[~accept]
    return out


def sample_poses(world: ToyWorld, n: int, *, generator: torch.Generator | None = None) -> torch.Tensor:
    """Draw ``n`` poses from ``p(theta | I)``.

    Args:
        world: the toy world.
        n: number of draws.
        generator: a seeded ``torch.Generator`` (default: torch's global one).

    Returns:
        Angles in ``[-pi, pi)``, shape ``(n,)``.

    Example:
        >>> w = make_world(3, kappas=(400.0,), means=(1.0,))
        >>> theta = sample_poses(w, 2000, generator=torch.Generator().manual_seed(0))
        >>> abs(float(theta.mean()) - 1.0) < 0.01
        True
    """
    if not isinstance(n, int) or n < 0:
        raise ValueError(f"n: must be a non-negative int, got {n!r}")
    j = torch.multinomial(world.weights, n, replacement=True, generator=generator) if n else \
        torch.zeros(0, dtype=torch.long)
    return _sample_von_mises(world.means[j], world.kappas[j], generator)


def sample_keypoints(world: ToyWorld, n: int, *, generator: torch.Generator | None = None):
    """Draw ``n`` keypoint configurations from ``p(k | I)``: a pose, then noisy projections.

    Args:
        world: the toy world.
        n: number of draws.
        generator: a seeded ``torch.Generator`` (default: torch's global one).

    Returns:
        ``(angles, k)``: the poses drawn, shape ``(n,)``, and the configurations
        ``k = k_theta + sigma * eps`` in pixels, shape ``(n, N, 2)``.
    """
    theta = sample_poses(world, n, generator=generator)
    eps = torch.randn(n, world.n_keypoints, 2, generator=generator, dtype=world.dtype)
    return theta, keypoints_at(world, theta) + world.sigma * eps


def _bessel_mixture(world: ToyWorld, a: torch.Tensor, b: torch.Tensor, s2: float) -> torch.Tensor:
    """log sum_j w_j I0(|kappa_j e^{-i mu_j} + (a + i b) / s2|) / I0(kappa_j), shape of a."""
    zr = world.kappas * torch.cos(world.means) + a[..., None] / s2  # (*, J)
    zi = -world.kappas * torch.sin(world.means) + b[..., None] / s2
    terms = torch.log(world.weights) + _log_i0(torch.hypot(zr, zi)) - _log_i0(world.kappas)
    return torch.logsumexp(terms, dim=-1)


def _dot_cross(d: torch.Tensor, K: torch.Tensor):
    """For ``sum_i d_i . R(theta) K_i = a cos(theta) - b sin(theta)``: a = d . K, b = d x K."""
    a = d[..., 0] * K[..., 0] + d[..., 1] * K[..., 1]
    b = d[..., 0] * K[..., 1] - d[..., 1] * K[..., 0]
    return a, b


def joint_log_density(world: ToyWorld, k) -> torch.Tensor:
    """``log p(k | I)``: the joint density of a whole keypoint configuration, in closed form.

    ``p(k | I) = int p(theta | I) N(k; k_theta, sigma^2 I) dtheta``: expanding the squared
    distance, ``|k - k_theta|^2 = sum_i |d_i|^2 + rho^2 - 2 (a cos(theta) - b sin(theta))``
    with ``d_i = k_i - c``, and the integral over ``theta`` is a Bessel function ``I0``.
    Evaluated at ``k = keypoints_at(world, theta)`` this is Eq. 3's ``p(k_theta | I)``.

    Args:
        world: the toy world.
        k: configurations in pixels, shape ``(*, N, 2)``.

    Returns:
        Log density w.r.t. ``d^(2N) k``, shape ``(*,)``.

    Example:
        >>> w = make_world(3, sigma=0.5, kappas=(50.0,))
        >>> k = keypoints_at(w, torch.tensor([0.0, 0.4]))
        >>> bool(torch.allclose(joint_log_density(w, k), joint_log_density_quadrature(w, k)))
        True
    """
    k = _configs(k, world)
    s2 = world.sigma ** 2
    d = k - world.centre  # (*, N, 2)
    a, b = _dot_cross(d, world.keypoints)
    a, b = a.sum(-1), b.sum(-1)  # (*,)
    quad = d.square().sum((-1, -2)) + world.rho ** 2
    n = world.n_keypoints
    return -n * math.log(2.0 * math.pi * s2) - quad / (2.0 * s2) + _bessel_mixture(world, a, b, s2)


def joint_log_density_quadrature(world: ToyWorld, k, m: int | None = None) -> torch.Tensor:
    """``log p(k | I)`` by brute force: Eq. 1's integral as a sum over ``m`` grid angles.

    Evaluates ``log sum_j (2 pi / m) p(theta_j | I) N(k; k_theta_j, sigma^2 I)`` with the
    Gaussian written out term by term, independently of :func:`joint_log_density`'s algebra.
    The integrand is smooth and periodic, so this (trapezoidal) sum converges exponentially.

    Args:
        world: the toy world.
        k: configurations in pixels, shape ``(*, N, 2)``.
        m: number of grid angles; default :func:`quadrature_size`. Memory is ``O(B m N)``.

    Returns:
        Log density w.r.t. ``d^(2N) k``, shape ``(*,)``.
    """
    k = _configs(k, world)
    m = quadrature_size(world) if m is None else m
    theta = angle_grid(m, dtype=world.dtype)
    k_grid = keypoints_at(world, theta)  # (m, N, 2)
    sq = (k[..., None, :, :] - k_grid).square().sum((-1, -2))  # (*, m)
    n, s2 = world.n_keypoints, world.sigma ** 2
    log_gauss = -n * math.log(2.0 * math.pi * s2) - sq / (2.0 * s2)
    return torch.logsumexp(pose_log_density(world, theta) + log_gauss, dim=-1) + math.log(2.0 * math.pi / m)


def marginal_log_density(world: ToyWorld, points) -> torch.Tensor:
    """``log p(k_i | I)``: each keypoint's marginal density (its heatmap), in closed form.

    ``p(k_i | I) = int p(theta | I) N(k_i; k_theta_i, sigma^2 I_2) dtheta``, one Bessel
    function per mixture component. Evaluated at ``keypoints_at(world, theta)`` it gives the
    ``p(k_theta_i | I)`` that Eq. 4 and Eq. 6 combine.

    Args:
        world: the toy world.
        points: one candidate position per keypoint, pixels, shape ``(*, N, 2)``
            (``points[..., i, :]`` is evaluated under keypoint ``i``'s marginal).

    Returns:
        Log densities w.r.t. pixel area, shape ``(*, N)``.
    """
    p = _configs(points, world, "points")
    s2 = world.sigma ** 2
    d = p - world.centre  # (*, N, 2)
    a, b = _dot_cross(d, world.keypoints)  # (*, N)
    quad = d.square().sum(-1) + world.radii.square()
    return -math.log(2.0 * math.pi * s2) - quad / (2.0 * s2) + _bessel_mixture(world, a, b, s2)


def log_heatmaps(world: ToyWorld) -> torch.Tensor:
    """The keypoints' heatmaps: ``p(k_i | I)`` at the pixel centres, as log-probabilities per pixel.

    Each channel is a log-softmax over its pixels (the library's ``log_heatmaps`` convention,
    ``log_heatmaps[i, v, u]``); the mass that falls outside the image, at most a 3-sigma tail
    by construction of :func:`make_world`, is renormalised away.

    Returns:
        Shape ``(N, image_size, image_size)``.

    Example:
        >>> h = log_heatmaps(make_world(3))
        >>> h.shape, bool(torch.allclose(h.exp().sum((-1, -2)), torch.ones(3, dtype=h.dtype)))
        (torch.Size([3, 32, 32]), True)
    """
    s = world.image_size
    r = torch.arange(s, dtype=world.dtype)
    v, u = torch.meshgrid(r, r, indexing="ij")
    pix = torch.stack([u, v], dim=-1)[:, :, None, :].expand(s, s, world.n_keypoints, 2)  # (H, W, N, 2)
    logp = marginal_log_density(world, pix).permute(2, 0, 1)  # (N, H, W)
    return torch.log_softmax(logp.reshape(world.n_keypoints, -1), dim=-1).reshape(logp.shape)


def posterior_log_density(world: ToyWorld, k, angles) -> torch.Tensor:
    """``log p(theta | k, I)``: the pose distribution once a keypoint configuration is known.

    By the chain rule, ``p(theta | k, I) = p(theta | I) N(k; k_theta, sigma^2 I) / p(k | I)``.
    It has width about ``sigma / rho`` radians around the best-fitting angle, so it tends to
    Eq. 2's Dirac delta as ``sigma -> 0``.

    Args:
        world: the toy world.
        k: configurations in pixels, shape ``(*, N, 2)``.
        angles: poses in radians, shape ``(m,)``.

    Returns:
        Log densities w.r.t. ``dtheta``, shape ``(*, m)``.
    """
    k = _configs(k, world)
    theta = _angles(angles, world)
    check_shape(theta, (None,), "angles")
    s2, n = world.sigma ** 2, world.n_keypoints
    d = k - world.centre
    a, b = _dot_cross(d, world.keypoints)
    a, b = a.sum(-1)[..., None], b.sum(-1)[..., None]  # (*, 1)
    quad = d.square().sum((-1, -2))[..., None] + world.rho ** 2
    sq = quad - 2.0 * (a * torch.cos(theta) - b * torch.sin(theta))  # |k - k_theta|^2, (*, m)
    log_gauss = -n * math.log(2.0 * math.pi * s2) - sq / (2.0 * s2)
    return pose_log_density(world, theta) + log_gauss - joint_log_density(world, k)[..., None]


def eq3_log_constant(world: ToyWorld) -> float:
    """``log (p(k_theta | I) / p(theta | I))`` in the limit ``sigma -> 0``: the constant Eq. 6's C absorbs.

    Near a pose, ``|k_theta - k_theta'| = rho |theta - theta'|``, the same for every pose
    because a rotation keeps distances; integrating the ``2N``-dimensional Gaussian along that
    curve leaves ``(2 pi sigma^2)^(-(2N - 1) / 2) / rho``.

    Returns:
        The log constant (a Python float).
    """
    n = world.n_keypoints
    return -(2 * n - 1) / 2.0 * math.log(2.0 * math.pi * world.sigma ** 2) - math.log(world.rho)


def quadrature_size(world: ToyWorld) -> int:
    """A number of grid angles that resolves everything in ``world`` (a multiple of 64, >= 256).

    The narrowest feature is the smaller of ``sigma / rho`` (the posterior's width) and
    ``1 / sqrt(N kappa_max)`` (the independent product's width); a grid step of a third of it
    makes grid sums of these smooth periodic functions exact to far below float32 precision.
    """
    kmax = float(world.kappas.max())
    width = min(world.sigma / world.rho, 1.0 / math.sqrt(max(world.n_keypoints * kmax, 1e-12)), 1.0)
    m = math.ceil(2.0 * math.pi * 3.0 / width / 64.0) * 64
    return max(256, m)


def angle_grid(m: int, *, dtype: torch.dtype | None = None, device=None) -> torch.Tensor:
    """``m`` equally spaced angles, the centres of cells of width ``2 pi / m`` covering ``[-pi, pi)``.

    Example:
        >>> angle_grid(4) / math.pi
        tensor([-0.7500, -0.2500,  0.2500,  0.7500], dtype=torch.float64)
    """
    if not isinstance(m, int) or m < 1:
        raise ValueError(f"m: must be a positive int, got {m!r}")
    dtype = torch.float64 if dtype is None else dtype
    return (torch.arange(m, dtype=dtype, device=device) + 0.5) * (2.0 * math.pi / m) - math.pi


def _grid_values(x, name: str) -> torch.Tensor:
    x = _as_float(x, name)
    check_shape(x, ("*", None), name)
    if bool(torch.isnan(x).any()) or bool((x == math.inf).any()):
        raise ValueError(f"{name}: must not hold NaN or +inf (-inf, a zero density, is fine)")
    return x


def _check_normalised(log_density: torch.Tensor, name: str) -> torch.Tensor:
    """Masses per cell, after checking the density integrates to 1 on angle_grid(m)."""
    m = log_density.shape[-1]
    total = torch.logsumexp(log_density, dim=-1).exp() * (2.0 * math.pi / m)
    if bool(((total - 1.0).abs() > 1e-6).any()):
        worst = float(total.flatten()[(total - 1.0).abs().flatten().argmax()])
        raise ValueError(f"{name}: must be a normalised log density on angle_grid({m}) (total mass 1), "
                         f"got total mass {worst:.6g}; pass it through normalise_log_density")
    return torch.softmax(log_density, dim=-1)


def normalise_log_density(log_values) -> torch.Tensor:
    """Normalise unnormalised log values on ``angle_grid(m)`` to a log density w.r.t. ``dtheta``.

    This is the normalisation constant ``C`` of Eq. 6, found by summing over the grid:
    the result ``f`` satisfies ``sum_j exp(f_j) * 2 pi / m = 1``.

    Args:
        log_values: unnormalised log values on the grid, shape ``(*, m)``; ``-inf`` allowed.

    Returns:
        Log densities, shape ``(*, m)``.

    Example:
        >>> f = normalise_log_density(torch.zeros(8))
        >>> round(float(f[0]), 4)  # uniform: -log(2 pi)
        -1.8379
    """
    x = _grid_values(log_values, "log_values")
    total = torch.logsumexp(x, dim=-1, keepdim=True)
    if bool((total == -math.inf).any()):
        raise ValueError("log_values: a row is -inf everywhere (zero mass), it cannot be normalised")
    return x - total - math.log(2.0 * math.pi / x.shape[-1])


def blur_log_density(log_density, kappa: float) -> torch.Tensor:
    """Circularly convolve a density on ``angle_grid(m)`` with a von Mises kernel of concentration ``kappa``.

    Computed with the FFT on the grid. In the toy world, Eq. 3 returns exactly the pose
    distribution blurred this way with ``kappa = rho^2 / sigma^2``.

    Args:
        log_density: normalised log density on the grid, shape ``(*, m)``.
        kappa: the kernel's concentration, >= 0 (0 blurs to the uniform density).

    Returns:
        The blurred log density, shape ``(*, m)``.
    """
    x = _grid_values(log_density, "log_density")
    _check_normalised(x, "log_density")
    if not (math.isfinite(kappa) and kappa >= 0):
        raise ValueError(f"kappa: must be a finite number >= 0, got {kappa!r}")
    m = x.shape[-1]
    step = 2.0 * math.pi / m
    offsets = torch.arange(m, dtype=x.dtype, device=x.device) * step  # kernel at offsets 0, h, 2h, ...
    kernel = von_mises_mixture_log_density(offsets, [0.0], [kappa], [1.0]).exp() * step
    kernel = kernel / kernel.sum()  # exact mass 1 on the grid
    p = x.exp()
    out = torch.fft.irfft(torch.fft.rfft(p, dim=-1) * torch.fft.rfft(kernel), n=m, dim=-1)
    # The FFT leaves round-off of ~1e-17 around zero; clamp so the log stays finite.
    return torch.log(out.clamp_min(torch.finfo(x.dtype).tiny))


def tau_combine(log_marginals, tau) -> torch.Tensor:
    """The tau family of approximations: ``(1 / tau) sum_i log p(k_theta_i | I)``.

    ``tau = 1`` is the independence assumption (Eq. 4, overconfident when keypoints are
    coupled); ``tau = N`` is the N-th root of Eq. 5 and Eq. 6 (exact for perfectly coupled
    keypoints, conservative otherwise). The result is unnormalised: pass it, on a grid, to
    :func:`normalise_log_density`.

    Args:
        log_marginals: ``log p(k_theta_i | I)``, shape ``(*, N)``.
        tau: a positive number, or a tensor broadcastable against ``(*,)`` (to sweep tau).

    Returns:
        Unnormalised log-likelihoods, shape ``(*,)`` broadcast with ``tau``.

    Example:
        >>> tau_combine(torch.tensor([-1.0, -2.0, -3.0]), 3)
        tensor(-2.)
    """
    lm = _as_float(log_marginals, "log_marginals")
    check_shape(lm, ("*", None), "log_marginals")
    t = _as_float(tau, "tau", lm.dtype)
    if not bool(torch.isfinite(t).all()) or bool((t <= 0).any()):
        raise ValueError("tau: must be positive and finite (1 = independent, N = coupled)")
    return lm.sum(-1) / t


def expected_log_likelihood(log_q, log_p) -> torch.Tensor:
    """``E_{theta ~ p}[log q(theta)]``: the mean log-likelihood of the truth under ``q``, exactly.

    The paper's meanLL metric averages ``log q`` at the true poses of many test images; when
    the truth is drawn from ``p``, that average tends to this grid sum. It is highest for
    ``q = p``, where it equals ``-H(p)``: ``E_p[log q] = -H(p) - KL(p || q)``.

    Args:
        log_q: the approximation, a normalised log density on ``angle_grid(m)``, shape ``(*, m)``.
        log_p: the reference the truth is drawn from, the same kind, broadcastable.

    Returns:
        Mean log-likelihood w.r.t. ``dtheta`` (nats), shape ``(*,)``.
    """
    lq = _grid_values(log_q, "log_q")
    lp = _grid_values(log_p, "log_p")
    P = _check_normalised(lp, "log_p")
    _check_normalised(lq, "log_q")
    lq_b = torch.broadcast_to(lq, torch.broadcast_shapes(lq.shape, P.shape))
    return torch.where(P > 0, P * lq_b, torch.zeros((), dtype=lq.dtype)).sum(-1)


def kl_divergence(log_p, log_q) -> torch.Tensor:
    """``KL(p || q) = sum_j P_j (log p_j - log q_j)``: nats lost by using ``q`` when the truth is ``p``.

    Args:
        log_p, log_q: normalised log densities on ``angle_grid(m)``, shape ``(*, m)``, broadcastable.

    Returns:
        Shape ``(*,)``, >= 0 (``inf`` where ``q`` is zero and ``p`` is not).
    """
    lp = _grid_values(log_p, "log_p")
    lq = _grid_values(log_q, "log_q")
    P = _check_normalised(lp, "log_p")
    _check_normalised(lq, "log_q")
    diff = lp - lq
    return torch.where(P > 0, P * diff, torch.zeros((), dtype=diff.dtype)).sum(-1)


def total_variation(log_p, log_q) -> torch.Tensor:
    """``(1/2) sum_j |P_j - Q_j|``: the fraction of probability mass in the wrong place, in [0, 1].

    Args:
        log_p, log_q: normalised log densities on ``angle_grid(m)``, shape ``(*, m)``, broadcastable.

    Returns:
        Shape ``(*,)``.
    """
    P = _check_normalised(_grid_values(log_p, "log_p"), "log_p")
    Q = _check_normalised(_grid_values(log_q, "log_q"), "log_q")
    return 0.5 * (P - Q).abs().sum(-1)


def coverage(log_q, log_p, levels) -> torch.Tensor:
    """How often the truth (drawn from ``p``) falls inside ``q``'s credible regions, per level.

    ``q``'s highest-density region at level ``alpha`` is the set of the most probable cells
    holding mass ``alpha`` under ``q`` (the last cell counted fractionally, so that regions
    grow continuously). A calibrated ``q`` has coverage ``alpha``; an overconfident one
    (regions too small) has less, an underconfident one more. ``coverage(p, p, alpha) == alpha``.

    Args:
        log_q: the approximation, a normalised log density on ``angle_grid(m)``, shape ``(*, m)``.
        log_p: the reference, the same kind, broadcastable.
        levels: nominal levels in ``(0, 1]``, shape ``(L,)``.

    Returns:
        Coverage ``P_{theta ~ p}(theta in region_alpha(q))``, shape ``(*, L)``.

    Example:
        >>> g = angle_grid(64)
        >>> p = normalise_log_density(-g ** 2)
        >>> coverage(p, p, torch.tensor([0.5, 0.9]))
        tensor([0.5000, 0.9000], dtype=torch.float64)
    """
    lq = _grid_values(log_q, "log_q")
    lp = _grid_values(log_p, "log_p")
    Q = _check_normalised(lq, "log_q")
    P = _check_normalised(lp, "log_p")
    shape = torch.broadcast_shapes(Q.shape, P.shape)
    Q, P = Q.expand(shape), P.expand(shape)
    lv = _as_float(levels, "levels", Q.dtype)
    check_shape(lv, (None,), "levels")
    if bool((lv <= 0).any()) or bool((lv > 1).any()) or not bool(torch.isfinite(lv).all()):
        raise ValueError("levels: nominal levels must lie in (0, 1]")
    order = torch.argsort(Q, dim=-1, descending=True, stable=True)
    Qs, Ps = Q.gather(-1, order), P.gather(-1, order)
    cq, cp = Qs.cumsum(-1), Ps.cumsum(-1)
    m = Q.shape[-1]
    alpha = lv.expand(*shape[:-1], lv.numel()).contiguous()
    idx = torch.searchsorted(cq.contiguous(), alpha).clamp(max=m - 1)  # first cell reaching alpha
    zero = torch.zeros(*shape[:-1], 1, dtype=Q.dtype)
    cq0 = torch.cat([zero, cq], -1)  # mass before cell j is cq0[j]
    cp0 = torch.cat([zero, cp], -1)
    before_q, before_p = cq0.gather(-1, idx), cp0.gather(-1, idx)
    frac = ((alpha - before_q) / Qs.gather(-1, idx).clamp_min(torch.finfo(Q.dtype).tiny)).clamp(0.0, 1.0)
    return before_p + frac * Ps.gather(-1, idx)


def gaussian_tau_star(radii, pose_std: float, sigma: float) -> float:
    """The tau that makes the tau family exact in the small-angle (Gaussian) limit of one pose mode.

    With a pose spread ``w`` (radians) and noise ``sigma`` (pixels), the exact Eq. 3 density has
    variance ``w^2 + sigma^2 / sum_i r_i^2``, while ``(prod_i p(k_theta_i | I))^(1/tau)`` has
    variance ``tau / sum_i 1 / (w^2 + sigma^2 / r_i^2)``. Equating them gives
    ``tau* = (w^2 + sigma^2 / sum r^2) * sum_i 1 / (w^2 + sigma^2 / r_i^2)``: 1 for a certain
    pose (independent keypoints), tending to ``N`` as the pose spread dominates (coupled).

    Args:
        radii: keypoint distances from the pin ``r_i`` in pixels, shape ``(N,)``.
        pose_std: ``w``, the pose spread in radians, >= 0.
        sigma: keypoint noise in pixels, > 0.

    Returns:
        ``tau*`` in ``[1, N]``.

    Example:
        >>> gaussian_tau_star([10.0] * 4, 0.0, 1.0), round(gaussian_tau_star([10.0] * 4, 1.0, 1.0), 3)
        (1.0, 3.97)
    """
    r = _as_float(radii, "radii", torch.float64).reshape(-1)
    if r.numel() == 0 or bool((r <= 0).any()) or not bool(torch.isfinite(r).all()):
        raise ValueError("radii: need one or more positive, finite keypoint distances (pixels)")
    if not (math.isfinite(pose_std) and pose_std >= 0):
        raise ValueError(f"pose_std: must be a finite number >= 0 (radians), got {pose_std!r}")
    if not (math.isfinite(sigma) and sigma > 0):
        raise ValueError(f"sigma: must be a positive number of pixels, got {sigma!r}")
    w2, s2 = pose_std ** 2, sigma ** 2
    exact = w2 + s2 / float(r.square().sum())
    return float(exact * (1.0 / (w2 + s2 / r.square())).sum())
