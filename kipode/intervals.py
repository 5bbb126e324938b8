"""Bootstrap intervals for results measured on a few crops per object, and paired differences.

An evaluation scores each object on its own crops, and its headline numbers are means: an object's
meanLL is the mean over its crops, the dataset's is the mean over objects of those (the paper's
score), the coverage of a credible region pools every crop. Each of them is a statistic of crops
drawn at random, so each gets a percentile bootstrap interval here: the crops are resampled with
replacement *within each object* (the objects are fixed, the crops are the sample), ``draws``
times, from a seeded generator, so an interval is reproducible to the last digit.

Two methods, or two approximations, scored on the *same* crops are compared by their paired
difference: the per-crop differences ``a - b`` resampled together, which removes the variation
between crops that both share. A difference is called a finding only when its paired interval
excludes 0 (:attr:`Interval.excludes_zero`).

Example:
    >>> iv = grouped_mean_interval({"a": [1.0, 2.0, 3.0], "b": [5.0, 5.0, 5.0]}, draws=500)
    >>> iv.estimate, iv.lo <= iv.estimate <= iv.hi, iv.hi <= 4.0
    (3.5, True, True)
    >>> paired_difference({"a": [1.0, 2.0]}, {"a": [1.0, 2.0]}).excludes_zero
    False
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "DRAWS",
    "Interval",
    "resample_indices",
    "bootstrap_interval",
    "grouped_mean_interval",
    "paired_difference",
]

#: Bootstrap draws of every interval (the percentiles of 2 000 draws move by about 0.01 standard errors).
DRAWS = 2000


@dataclass(frozen=True)
class Interval:
    """A statistic and its bootstrap interval.

    Attributes:
        estimate: the statistic on the crops as measured.
        lo, hi: the interval's ends (percentiles ``(1 - level) / 2`` and ``(1 + level) / 2`` of the draws).
        level: the interval's coverage, 0.95 by default.
    """

    estimate: float
    lo: float
    hi: float
    level: float = 0.95

    @property
    def excludes_zero(self) -> bool:
        """Whether 0 lies outside ``[lo, hi]``: a difference that is a finding."""
        return self.lo > 0 or self.hi < 0

    def to_json(self) -> list[float]:
        """``[lo, hi]``: the form beside each number in kipode's JSON (``"mean_ll_ci"``, ...)."""
        return [float(self.lo), float(self.hi)]

    def __format__(self, spec: str) -> str:
        """``f"{iv:.2f}"`` -> ``"3.06 [2.98, 3.14]"`` (the format applies to all three numbers)."""
        spec = spec or ".3f"
        return f"{self.estimate:{spec}} [{self.lo:{spec}}, {self.hi:{spec}}]"


def _check_groups(values_by_group: Mapping[str, Sequence[float]], name: str) -> dict[str, np.ndarray]:
    if not isinstance(values_by_group, Mapping) or not values_by_group:
        raise ValueError(f"{name}: need a non-empty mapping group -> values, "
                         f"got {type(values_by_group).__name__}")
    out = {}
    for group, values in values_by_group.items():
        v = np.asarray(values, dtype=np.float64)
        if v.ndim != 1 or v.size == 0:
            raise ValueError(f"{name}[{group!r}]: need a non-empty 1-D sequence of numbers, "
                             f"got shape {v.shape}")
        if not np.isfinite(v).all():
            raise ValueError(f"{name}[{group!r}]: {int((~np.isfinite(v)).sum())} values are not finite")
        out[group] = v
    return out


def _check_level(level: float, draws: int) -> None:
    if not 0 < level < 1:
        raise ValueError(f"level: must lie in (0, 1), got {level}")
    if int(draws) < 10:
        raise ValueError(f"draws: need at least 10 bootstrap draws, got {draws}")


def resample_indices(sizes: Mapping[str, int], *, draws: int = DRAWS, seed: int = 0) -> dict[str, np.ndarray]:
    """The bootstrap's resampling: for each group of ``n`` crops, ``(draws, n)`` indices drawn with
    replacement, from ``numpy.random.default_rng(seed)`` in the groups' order (so equal sizes and seed
    give equal indices: every statistic of one result is resampled the same way)."""
    rng = np.random.default_rng(seed)
    return {g: rng.integers(0, int(n), size=(int(draws), int(n))) for g, n in sizes.items()}


def _percentiles(samples: np.ndarray, level: float) -> tuple[float, float]:
    lo, hi = np.percentile(samples, [50 * (1 - level), 50 * (1 + level)])
    return float(lo), float(hi)


def bootstrap_interval(sizes: Mapping[str, int], statistic: Callable[[Mapping[str, np.ndarray]], float], *,
                       draws: int = DRAWS, seed: int = 0, level: float = 0.95) -> Interval:
    """The percentile interval of any statistic of crops grouped by object.

    Args:
        sizes: group -> number of crops.
        statistic: ``statistic({group: indices})`` -> a float; called once with every group's
            ``arange(n)`` (the estimate) and once per draw with resampled ``(n,)`` indices.
        draws, seed, level: the bootstrap's draws, its generator's seed, the interval's coverage.

    Returns:
        The :class:`Interval` (``estimate`` is the statistic on all crops).
    """
    _check_level(level, draws)
    if not sizes or any(int(n) < 1 for n in sizes.values()):
        raise ValueError(f"sizes: need at least one crop in every group, got {dict(sizes)}")
    estimate = float(statistic({g: np.arange(int(n)) for g, n in sizes.items()}))
    idx = resample_indices(sizes, draws=draws, seed=seed)
    samples = np.array([statistic({g: i[d] for g, i in idx.items()}) for d in range(int(draws))])
    return Interval(estimate, *_percentiles(samples, level), level)


def grouped_mean_interval(values_by_group: Mapping[str, Sequence[float]], *, pooled: bool = False,
                          draws: int = DRAWS, seed: int = 0, level: float = 0.95) -> Interval:
    """The mean over groups of the groups' means (the paper's meanLL over objects), or with
    ``pooled=True`` the mean over all values (a coverage over all crops), with its interval.

    The crops are resampled within each group (:func:`resample_indices`); computed for all draws at
    once. One group gives the interval of that group's mean.

    Args:
        values_by_group: group -> ``(n_g,)`` per-crop values (finite).
        pooled: average all values (groups weighted by their sizes) instead of the groups' means.
        draws, seed, level: as in :func:`bootstrap_interval`.

    Returns:
        The :class:`Interval`.

    Raises:
        ValueError: an empty group, a value that is not finite, a level outside (0, 1).
    """
    _check_level(level, draws)
    groups = _check_groups(values_by_group, "values_by_group")
    idx = resample_indices({g: v.size for g, v in groups.items()}, draws=draws, seed=seed)
    if pooled:
        total = sum(v.size for v in groups.values())
        samples = sum(v[idx[g]].sum(axis=1) for g, v in groups.items()) / total  # (draws,)
        estimate = float(sum(v.sum() for v in groups.values()) / total)
    else:
        samples = np.mean([v[idx[g]].mean(axis=1) for g, v in groups.items()], axis=0)  # (draws,)
        estimate = float(np.mean([v.mean() for v in groups.values()]))
    return Interval(estimate, *_percentiles(samples, level), level)


def paired_difference(a_by_group: Mapping[str, Sequence[float]], b_by_group: Mapping[str, Sequence[float]],
                      *, pooled: bool = False, draws: int = DRAWS, seed: int = 0,
                      level: float = 0.95) -> Interval:
    """``A - B`` on the same crops, with the interval of the per-crop differences resampled together.

    Args:
        a_by_group, b_by_group: group -> per-crop values of the two methods, the same groups and
            the same crops in the same order (so ``a[g][i]`` and ``b[g][i]`` score one crop).
        pooled, draws, seed, level: as in :func:`grouped_mean_interval`.

    Returns:
        The :class:`Interval` of the mean difference (over groups of the groups' means, or pooled).

    Raises:
        ValueError: the groups or their sizes differ (the crops cannot be paired).
    """
    a = _check_groups(a_by_group, "a_by_group")
    b = _check_groups(b_by_group, "b_by_group")
    if list(a) != list(b):
        raise ValueError(f"a_by_group, b_by_group: need the same groups in the same order to pair, got "
                         f"{list(a)} and {list(b)}")
    for g in a:
        if a[g].size != b[g].size:
            raise ValueError(f"a_by_group[{g!r}], b_by_group[{g!r}]: {a[g].size} and {b[g].size} crops; "
                             "a paired difference needs the same crops")
    differences = {g: a[g] - b[g] for g in a}
    return grouped_mean_interval(differences, pooled=pooled, draws=draws, seed=seed, level=level)
