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

from kipode.approximations import Tau
from kipode.evaluate import evaluate_cases
from kipode.metrics import (
    DEFAULT_LEVELS,
    check_levels,
    coverage,
    credible_mass_bounds,
    level_key,
    nearest_cells,
    randomized_credible_mass,
    skip_credible_draws,
)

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
    "tau_grid",
    "fit_tau",
]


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

    @classmethod
    def from_scores(cls, taus: Sequence[float], mean_ll: Sequence[float],
                    coverage: Sequence[dict[float, float]], n_cases: int, levels: Sequence[float]) -> TauFit:
        """The two fitted taus from a grid's scores (:func:`fit_tau`'s rule, for any way of scoring).

        Args:
            taus: the grid, ascending; mean_ll, coverage: the scores at each grid tau; n_cases, levels:
                as the attributes.
        """
        grid, lls, covs, lv = list(taus), list(mean_ll), list(coverage), tuple(levels)
        k = max(range(len(grid)), key=lambda i: lls[i])
        best = grid[k]
        if 0 < k < len(grid) - 1:  # the vertex of the parabola through the best and its neighbours (log tau)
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
        return cls(float(best), float(grid[j]), tuple(float(t) for t in grid), tuple(float(x) for x in lls),
                   tuple(covs), int(n_cases), lv)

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


def tau_grid(taus: Sequence[float]) -> list[float]:
    """A grid of taus to score, checked: each a positive number, duplicates dropped, ascending.

    Raises:
        ValueError: naming ``taus`` (empty, or not positive numbers).

    Example:
        >>> tau_grid([8, 4, 8.0])
        [4.0, 8.0]
    """
    try:
        grid = sorted({Tau(float(t)).tau for t in taus})
    except (TypeError, ValueError) as err:
        raise ValueError(f"taus: expected positive numbers, got {taus!r} ({err})") from err
    if not grid:
        raise ValueError("taus: empty; give the grid of taus to score")
    return grid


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
    if len(cases) == 0:
        raise ValueError("cases: empty, need validation cases to fit tau on")
    lv = check_levels(levels)
    if taus is None:
        taus = default_taus(max(int(c.log_heatmaps.shape[0]) for c in cases))
    grid = tau_grid(taus)
    lls, covs = [], []
    for tau in grid:
        res = evaluate_cases(cases, recursion=recursion, approx=Tau(tau), levels=lv, seed=seed,
                             true_position=true_position, translation_steps=translation_steps,
                             progress=progress)
        lls.append(res.mean_ll)
        covs.append(res.coverage())
    return TauFit.from_scores(grid, lls, covs, len(cases), lv)
