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

The calibrated tau (:func:`fit_tau`). The tau family ``log p = (1/tau) sum_i log p_i`` runs from
the independent product (tau = 1, Eq. 4) to Eq. 6 (tau = N). On validation crops, :func:`fit_tau`
scores a grid of taus and reports two: the one that maximises meanLL (refined between grid points
by a parabola in log tau) and the one whose coverage lies closest to the nominal levels. For a
rotation distribution of Gaussian shape both sit near ``2N/d`` (d = 3): each 2-D keypoint pins 2
of the 3 degrees of freedom, so the product of the N marginals is about ``2N/3`` times too
confident. Its assumptions: the validation crops are like the test crops (same network, objects,
occlusion), and one tau fits all objects.

Example:
    >>> coverage([0.1, 0.6, 0.92, 0.99], levels=(0.5, 0.9, 0.95))
    {0.5: 0.25, 0.9: 0.5, 0.95: 0.75}
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from kipode._checks import as_tensor, check_finite, check_shape, flatten_batch_dims

__all__ = [
    "DEFAULT_LEVELS",
    "nearest_cells",
    "check_levels",
    "coverage",
    "credible_mass_bounds",
    "randomized_credible_mass",
    "skip_credible_draws",
    "level_key",
    "TauFit",
    "default_taus",
    "fit_tau",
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
    u = torch.rand(lo.shape, generator=generator, dtype=torch.float64)  # skip_credible_draws mirrors it
    return lo + u * (hi - lo)


def skip_credible_draws(R, generator: torch.Generator | None) -> None:
    """Advance ``generator`` exactly as :func:`randomized_credible_mass` at rotations ``R`` would,
    computing nothing: a process that scores only its shard of the cases draws past the others'.

    Example:
        >>> a, b = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
        >>> from kipode.distribution import RotationDistribution
        >>> _ = randomized_credible_mass(RotationDistribution.uniform(0), torch.eye(3), generator=a)
        >>> skip_credible_draws(torch.eye(3), b)
        >>> bool(torch.rand(1, generator=a) == torch.rand(1, generator=b))
        True
    """
    if generator is not None:
        torch.rand(torch.as_tensor(R).shape[:-2], generator=generator, dtype=torch.float64)


# ----------------------------------------------------------------------------- the calibrated tau


@dataclass(frozen=True)
class TauFit:
    """What :func:`fit_tau` found on its validation cases.

    Attributes:
        tau_mean_ll: the tau that maximises meanLL (the parabola's vertex in log tau through the
            best grid tau and its neighbours; the best grid tau at an end of the grid).
        tau_coverage: the grid tau whose coverage is closest to nominal (least mean
            ``|coverage(alpha) - alpha|`` over the levels; ties: the higher meanLL).
        taus: the grid of taus scored, ascending.
        mean_ll: meanLL (mean over objects) at each grid tau.
        coverage: ``{alpha: coverage}`` at each grid tau.
        n_cases: the number of validation cases.
        levels: the credible levels.
    """

    tau_mean_ll: float
    tau_coverage: float
    taus: tuple[float, ...]
    mean_ll: tuple[float, ...]
    coverage: tuple[dict[float, float], ...]
    n_cases: int
    levels: tuple[float, ...]

    def to_json(self) -> dict:
        """``{"tau_mean_ll", "tau_coverage", "n_cases", "taus", "mean_ll", "coverage": [{"0.5": ...}]}``."""
        return {"tau_mean_ll": float(self.tau_mean_ll), "tau_coverage": float(self.tau_coverage),
                "n_cases": int(self.n_cases), "taus": [float(t) for t in self.taus],
                "mean_ll": [float(x) for x in self.mean_ll],
                "coverage": [{level_key(a): float(c) for a, c in cov.items()} for cov in self.coverage]}

    def table(self) -> str:
        """One line per grid tau: meanLL and coverage, the two fitted taus marked."""
        head = "".join(f"  cov{level_key(a):<5}" for a in self.levels)
        lines = [f"fit_tau on {self.n_cases} validation cases: meanLL-optimal tau {self.tau_mean_ll:.3g}, "
                 f"coverage-matching tau {self.tau_coverage:.3g}", f"{'tau':>8}{'meanLL':>9}{head}"]
        for tau, ll, cov in zip(self.taus, self.mean_ll, self.coverage):
            mark = " <- coverage" if tau == self.tau_coverage else ""
            lines.append(f"{tau:8.3g}{ll:9.3f}" + "".join(f"  {c:8.2f}" for c in cov.values()) + mark)
        return "\n".join(lines)


def default_taus(n_keypoints: int, per_octave: int = 3) -> tuple[float, ...]:
    """A geometric grid of taus from 1 (Eq. 4) to ``N`` (Eq. 6), ``per_octave`` values per doubling.

    Example:
        >>> [round(t, 2) for t in default_taus(16)]
        [1.0, 1.26, 1.59, 2.0, 2.52, 3.17, 4.0, 5.04, 6.35, 8.0, 10.08, 12.7, 16.0]
    """
    if isinstance(n_keypoints, bool) or not isinstance(n_keypoints, int) or n_keypoints < 2:
        raise ValueError(f"n_keypoints: must be an int >= 2, got {n_keypoints!r}")
    steps = max(1, math.ceil(per_octave * math.log2(n_keypoints)))
    return tuple(float(n_keypoints) ** (k / steps) for k in range(steps + 1))


def fit_tau(cases, *, taus: Sequence[float] | None = None, recursion: int = 2,
            levels: Sequence[float] = DEFAULT_LEVELS, seed: int = 0, true_position: bool = False,
            translation_steps: int = 11, progress: bool = False) -> TauFit:
    """The calibrated tau: fit the tau of ``(1/tau) sum_i log p_i`` on validation cases.

    Every tau of the grid scores the cases with the paper's protocol
    (:func:`kipode.evaluate.evaluate_cases`); the result reports the tau of the best meanLL and
    the tau of the best-matching coverage. Use cases disjoint from the test cases: the fitted tau
    is a parameter of the method, and fitting it on the test crops would flatter it.

    Args:
        cases: the validation cases (``kipode.cases.EvalCase``).
        taus: the grid of taus, each > 0 (default :func:`default_taus` of the cases' ``N``).
        recursion: HEALPix level of the grid (dense up to 3).
        levels: credible levels of the coverage.
        seed: seed of the tie-breaking draws (the same for every tau).
        true_position: centre the translation grid on the true position.
        translation_steps: translation grid points per image axis.
        progress: show tqdm bars.

    Returns:
        A :class:`TauFit`.

    Raises:
        ValueError: for no cases, an empty grid or a tau <= 0 (naming ``taus``).
    """
    from kipode.evaluate import evaluate_cases  # evaluate imports this module: import it when used
    from kipode.likelihood import parse_approx

    if len(cases) == 0:
        raise ValueError("cases: empty, need validation cases to fit tau on")
    lv = check_levels(levels)
    if taus is None:
        taus = default_taus(max(int(c.log_heatmaps.shape[0]) for c in cases))
    try:
        grid = sorted({parse_approx(float(t)) for t in taus})
    except (TypeError, ValueError) as err:
        raise ValueError(f"taus: expected positive numbers, got {taus!r} ({err})") from err
    if not grid:
        raise ValueError("taus: empty")
    lls, covs = [], []
    for tau in grid:
        res = evaluate_cases(cases, recursion=recursion, approx=tau, levels=lv, seed=seed,
                             true_position=true_position, translation_steps=translation_steps,
                             progress=progress)
        lls.append(res.mean_ll)
        covs.append(res.coverage())
    k = max(range(len(grid)), key=lambda i: lls[i])
    best = grid[k]
    if 0 < k < len(grid) - 1:  # the vertex of the parabola through the best and its neighbours, in log tau
        x = [math.log(grid[i]) for i in (k - 1, k, k + 1)]
        y = [lls[i] for i in (k - 1, k, k + 1)]
        d1, d2 = (y[1] - y[0]) / (x[1] - x[0]), (y[2] - y[1]) / (x[2] - x[1])
        curv = (d2 - d1) / (x[2] - x[0])
        if curv < 0:
            vertex = (x[0] + x[1]) / 2 - d1 / (2 * curv)
            if x[0] < vertex < x[2]:
                best = math.exp(vertex)
    miss = [sum(abs(c[a] - a) for a in lv) / len(lv) for c in covs]
    j = min(range(len(grid)), key=lambda i: (round(miss[i], 12), -lls[i]))
    return TauFit(float(best), float(grid[j]), tuple(float(t) for t in grid), tuple(float(x) for x in lls),
                  tuple(covs), len(cases), lv)
