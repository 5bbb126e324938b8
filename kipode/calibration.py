"""Calibration of rotation distributions: credible masses, coverage of highest-density regions.

The paper argues that the coupled approximation (Eq. 6) is conservative -- it spreads mass
rather than concentrating it -- but never measures it. Calibration makes that measurable.

The scheme. For a distribution on the grid and a true rotation ``R`` in cell ``j``, sort the
cells by density, highest first. The *highest-density region* (HDR) of level ``alpha`` is the
smallest prefix of that order holding mass ``alpha``. ``R`` lies inside it when the mass of the
cells *more* probable than cell ``j`` is below ``alpha``; the *credible mass* of ``R`` summarises
this as one number ``c`` in ``[0, 1]``, and "inside the HDR of level alpha" reads ``c <= alpha``.
The *coverage* at level ``alpha`` is the fraction of test images with ``c <= alpha``; a
calibrated method has coverage ``alpha``, a conservative one at least ``alpha``, an
overconfident one less.

Ties. Cells of equal density (a uniform distribution, or the floor of keypoints projected
outside the crop) make ``c`` ambiguous: anywhere between ``lo``, the mass strictly more probable
than cell ``j``, and ``hi = lo + `` the mass of ``j``'s tie group. :func:`credible_mass_bounds`
returns both; :func:`randomized_credible_mass` draws ``c`` uniformly between them (the
randomised probability integral transform), which makes ``c`` exactly uniform on ``[0, 1]``
when ``R`` is drawn from the distribution itself -- so calibration is measured without a bias
from the grid's resolution or from ties.

Example:
    >>> coverage([0.1, 0.6, 0.92, 0.99], levels=(0.5, 0.9, 0.95))
    {0.5: 0.25, 0.9: 0.5, 0.95: 0.75}
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from kipode._checks import as_tensor, check_finite, check_shape, flatten_batch_dims

__all__ = [
    "DEFAULT_LEVELS",
    "nearest_cells",
    "check_levels",
    "coverage",
    "credible_mass_bounds",
    "randomized_credible_mass",
    "level_key",
]

DEFAULT_LEVELS = (0.5, 0.9, 0.95)


def level_key(level: float) -> str:
    """The JSON key of a credible level: ``0.5 -> "0.5"``, ``0.95 -> "0.95"``."""
    return f"{float(level):g}"


def check_levels(levels: Sequence[float]) -> tuple[float, ...]:
    """Validate credible levels (each strictly between 0 and 1) and return them as floats."""
    try:
        out = tuple(float(x) for x in levels)
    except TypeError as err:
        raise ValueError(f"levels: expected a sequence of floats, got {levels!r}") from err
    if not out or any(not 0.0 < x < 1.0 for x in out):
        raise ValueError(f"levels: expected credible levels strictly between 0 and 1, got {list(levels)}")
    return out


def coverage(credible_masses, levels: Sequence[float] = DEFAULT_LEVELS) -> dict[float, float]:
    """Fraction of true rotations inside the highest-density region of each credible level.

    Args:
        credible_masses: the credible mass ``c`` of each image's true rotation, shape ``(n,)``,
            values in ``[0, 1]`` (from :func:`randomized_credible_mass` or
            ``RotationDistribution.credible_mass``).
        levels: credible levels ``alpha``, each strictly between 0 and 1.

    Returns:
        ``{alpha: fraction of images with c <= alpha}``.

    Raises:
        ValueError: for an empty input, values outside ``[0, 1]`` or NaN, or bad levels.

    Example:
        >>> round(coverage(torch.linspace(0.0, 1.0, 101), levels=(0.5,))[0.5], 4)  # 51 of 101
        0.505
    """
    lv = check_levels(levels)
    c = as_tensor(credible_masses, "credible_masses").to(torch.float64).reshape(-1)
    if c.numel() == 0:
        raise ValueError("credible_masses: empty, need at least one image")
    check_finite(c, "credible_masses")
    eps = 1e-6  # masses summed in float32 may overshoot 1 by rounding
    if bool((c < -eps).any()) or bool((c > 1 + eps).any()):
        raise ValueError("credible_masses: values must lie in [0, 1] (masses of probability)")
    return {a: float((c <= a).to(torch.float64).mean()) for a in lv}


def nearest_cells(dist, R: torch.Tensor) -> torch.Tensor:
    """Indices of the grid cells of ``dist`` nearest to rotations ``R`` (n, 3, 3)."""
    if hasattr(dist, "nearest"):
        return dist.nearest(R)
    from kipode.so3 import nearest

    recursion = getattr(dist, "recursion", None)
    grid = dist.grid
    if recursion is not None and grid.shape[0] == 72 * 8 ** int(recursion):
        return nearest(int(recursion), R.to(grid.dtype))  # a full HEALPix level: the O(1) search
    return nearest(grid, R.to(grid.dtype))  # any other set of rotations: exhaustive, chunked


def credible_mass_bounds(dist, R) -> tuple[torch.Tensor, torch.Tensor]:
    """The credible mass of rotations ``R``, as the interval ties leave it.

    Args:
        dist: a ``RotationDistribution`` (its ``grid``, ``log_density`` and ``mass``).
        R: rotations, shape ``(*, 3, 3)``; each is read at its nearest grid cell.

    Returns:
        ``(lo, hi)``, each of shape ``(*,)``: ``lo`` the mass of the cells strictly more
        probable than ``R``'s cell, ``hi`` the mass of the cells at least as probable
        (``hi - lo`` is the mass of ``R``'s tie group, its own cell included).

    Example:
        >>> from kipode.distribution import RotationDistribution
        >>> u = RotationDistribution.uniform(0)
        >>> lo, hi = credible_mass_bounds(u, u.grid[3])
        >>> round(float(lo), 6), round(float(hi), 6)
        (0.0, 1.0)
    """
    R = as_tensor(R, "R")
    check_shape(R, ("*", 3, 3), "R")
    Rf, batch = flatten_batch_dims(R, end_dim=-3)
    idx = nearest_cells(dist, Rf)
    logd = dist.log_density.to(torch.float64)
    # Sort once: tail[i] is the mass of the cells whose density is >= the i-th smallest, so the
    # mass at least as probable as d is tail[first index with density >= d] and the mass strictly
    # more probable is tail[first index with density > d] (exact float equality is a tie).
    ld_sorted, order = torch.sort(logd)
    mass = dist.mass.to(torch.float64)[order]
    tail = torch.cat([mass.flip(0).cumsum(0).flip(0), mass.new_zeros(1)])  # (M + 1,)
    d = logd[idx].contiguous()  # (n,)
    hi = tail[torch.searchsorted(ld_sorted, d, side="left")].clamp(0.0, 1.0)
    lo = tail[torch.searchsorted(ld_sorted, d, side="right")].clamp(0.0, 1.0)
    return lo.reshape(batch), hi.reshape(batch)


def randomized_credible_mass(dist, R, *, generator: torch.Generator | None = None) -> torch.Tensor:
    """The credible mass of rotations ``R`` with ties broken at random (the randomised PIT).

    ``c = lo + U * (hi - lo)`` with ``U`` uniform on ``[0, 1]`` and ``(lo, hi)`` from
    :func:`credible_mass_bounds`. If ``R`` is drawn from ``dist`` itself, ``c`` is exactly
    uniform on ``[0, 1]``, so the coverage of level ``alpha`` is ``alpha`` on average.

    Args:
        dist: a ``RotationDistribution``.
        R: rotations, shape ``(*, 3, 3)``.
        generator: a seeded ``torch.Generator`` for reproducible draws.

    Returns:
        Credible masses in ``[0, 1]``, float64, shape ``(*,)``.

    Example:
        >>> from kipode.distribution import RotationDistribution
        >>> u = RotationDistribution.uniform(0)
        >>> c = randomized_credible_mass(u, u.grid, generator=torch.Generator().manual_seed(0))
        >>> c.shape, bool(((c >= 0) & (c <= 1)).all())
        (torch.Size([72]), True)
    """
    lo, hi = credible_mass_bounds(dist, R)
    u = torch.rand(lo.shape, generator=generator, dtype=torch.float64)
    return lo + u * (hi - lo)
