"""The metrics of the evaluation: meanLL, credible masses and coverage, spread, and their results.

The lowest layer of the evaluation (metrics < cases and oracles < the protocol < the comparison <
the pipeline): pure functions of distributions and numbers, and the containers of per-crop values.

* The paper's metric (section 4): the log density of the rotation distribution at the grid cell
  nearest to the true rotation (w.r.t. the SO(3) measure of volume ``pi^2``); an object's meanLL
  averages its crops (:func:`mean_ll`), the dataset's averages the objects
  (:func:`mean_ll_over_objects`). References: the uniform ``-log(pi^2) = -2.29``
  (:func:`uniform_ll`) and all mass on the true cell, ``log(M / pi^2)`` (:func:`upper_bound`).
* Calibration: the credible mass of the truth (:func:`credible_mass_bounds`, the randomised
  :func:`randomized_credible_mass`) and the coverage of the highest-density regions
  (:func:`coverage`); the scheme is explained in :mod:`kipode.calibration`.
* :func:`symmetric_mass`: the mass on the cells of all symmetric equivalents of the truth.
* :class:`EvalCase` (one test crop: what every metric reads), :class:`ObjectResult` (the per-crop
  values of one object) and :class:`EvaluationResult` (per object, with the JSON of
  ``evaluate --json`` and the table).
* Intervals (:mod:`kipode.intervals`): every mean above gets a bootstrap 95 % interval, the crops
  resampled within objects (:meth:`EvaluationResult.mean_ll_interval`, :func:`result_fields`), and
  two results on the same crops their paired difference (:func:`paired_mean_ll`).

Example:
    >>> round(uniform_ll(), 4), [round(upper_bound(s), 1) for s in (2, 3, 4, 5)]
    (-2.2895, [6.1, 8.2, 10.3, 12.4])
    >>> coverage([0.1, 0.6, 0.92, 0.99], levels=(0.5, 0.9, 0.95))
    {0.5: 0.25, 0.9: 0.5, 0.95: 0.75}
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import torch

from kipode._checks import as_tensor, check_finite, check_shape, flatten_batch_dims
from kipode.approximations import CropContext
from kipode.distribution import LOG_UNIFORM, log_density_bound
from kipode.intervals import DRAWS, Interval, grouped_mean_interval, paired_difference
from kipode.so3 import check_recursion, grid_size, nearest

__all__ = [
    "DEFAULT_LEVELS",
    "level_key",
    "check_levels",
    "coverage",
    "nearest_cells",
    "credible_mass_bounds",
    "randomized_credible_mass",
    "skip_credible_draws",
    "uniform_ll",
    "upper_bound",
    "mean_ll",
    "mean_ll_per_object",
    "mean_ll_over_objects",
    "symmetric_mass",
    "EvalCase",
    "ObjectResult",
    "EvaluationResult",
    "result_fields",
    "paired_mean_ll",
    "paired_from_json",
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


# ----------------------------------------------------------------------------- the paper's metric


def uniform_ll() -> float:
    """The log density of the uniform distribution on SO(3): ``-log(pi^2) = -2.2895``."""
    return LOG_UNIFORM


def upper_bound(recursion: int) -> float:
    """The largest log density a grid can give: all mass on one cell, ``log(M / pi^2)``
    (:func:`kipode.distribution.log_density_bound`).

    Example:
        >>> round(upper_bound(3), 3)
        8.226
    """
    return log_density_bound(check_recursion(recursion))


def mean_ll(log_likelihoods) -> float:
    """The mean of per-image log-likelihoods (the meanLL of one object).

    Args:
        log_likelihoods: shape ``(n,)``, natural logs of densities w.r.t. the SO(3) measure.

    Raises:
        ValueError: for an empty input or a NaN / infinite value.

    Example:
        >>> mean_ll([1.0, 2.0, 4.5])
        2.5
    """
    x = as_tensor(log_likelihoods, "log_likelihoods", dtype=torch.float64).reshape(-1)
    if x.numel() == 0:
        raise ValueError("log_likelihoods: empty, need at least one image")
    check_finite(x, "log_likelihoods")
    return float(x.mean())


def mean_ll_per_object(log_likelihoods_by_object: Mapping[str, Iterable[float]]) -> dict[str, float]:
    """meanLL of each object: the mean over its images.

    Example:
        >>> mean_ll_per_object({"box": [4.0, 6.0], "bowl": [-1.0]})
        {'box': 5.0, 'bowl': -1.0}
    """
    if not log_likelihoods_by_object:
        raise ValueError("log_likelihoods_by_object: empty, need at least one object")
    return {name: mean_ll(list(v)) for name, v in log_likelihoods_by_object.items()}


def mean_ll_over_objects(per_object: Mapping[str, float]) -> float:
    """The dataset's score: the mean of the objects' meanLLs (each object counts once).

    Example:
        >>> mean_ll_over_objects({"box": 5.0, "bowl": -1.0})
        2.0
    """
    if not per_object:
        raise ValueError("per_object: empty, need at least one object")
    return mean_ll(list(per_object.values()))


def symmetric_mass(dist, R_true, symmetries) -> torch.Tensor:
    """The probability mass on the cells of all symmetric equivalents of the true rotation.

    An object symmetry ``S`` (``mesh`` invariant under ``X -> S X``) makes ``R @ S`` look exactly
    like ``R``, so a perfect estimate splits its mass over the cells nearest to the ``R @ S``.
    This sums the mass of those cells (each counted once); with the identity alone it is the
    mass of the one true cell, the paper's plain metric in mass form.

    Args:
        dist: a ``RotationDistribution`` (``grid``, ``mass``).
        R_true: true rotations ``cam_R_obj``, shape ``(*, 3, 3)``.
        symmetries: the object's symmetry rotations, shape ``(S, 3, 3)`` (identity included,
            e.g. ``ObjectModel.symmetries()``).

    Returns:
        Masses in ``[0, 1]``, float64, shape ``(*,)``.

    Example:
        >>> from kipode.distribution import RotationDistribution
        >>> u = RotationDistribution.uniform(1)
        >>> Rz180 = torch.diag(torch.tensor([-1.0, -1.0, 1.0]))
        >>> S = torch.stack([torch.eye(3), Rz180])
        >>> round(float(symmetric_mass(u, torch.eye(3), S) * 576), 3)
        2.0
    """
    R = as_tensor(R_true, "R_true")
    check_shape(R, ("*", 3, 3), "R_true")
    S = as_tensor(symmetries, "symmetries", dtype=R.dtype)
    check_shape(S, (None, 3, 3), "symmetries")
    if S.shape[0] == 0:
        raise ValueError("symmetries: empty; pass at least the identity")
    Rf, batch = flatten_batch_dims(R, end_dim=-3)  # (n, 3, 3)
    eq = Rf[:, None] @ S[None]  # (n, S, 3, 3)
    idx = nearest_cells(dist, eq.reshape(-1, 3, 3)).reshape(eq.shape[:2])  # (n, S)
    mass = dist.mass.to(torch.float64)
    out = torch.stack([mass[torch.unique(row)].sum() for row in idx]) if len(idx) else mass.new_zeros(0)
    return out.clamp(0.0, 1.0).reshape(batch)  # (*,)


# ----------------------------------------------------------------------------- results


@dataclass
class ObjectResult:
    """Per-image numbers of one object, and their summaries.

    Attributes:
        name: the object's name.
        log_likelihoods: log density at the true cell, one per image (the paper's metric).
        spreads: expected angular error around the truth, radians, one per image.
        credible_masses: randomised credible mass of the truth, one per image.
        true_masses: mass of the true cell, one per image.
        symmetric_masses: mass on the cells of all symmetric equivalents, one per image
            (empty when the object has no symmetry besides the identity).
    """

    name: str
    log_likelihoods: list[float] = field(default_factory=list)
    spreads: list[float] = field(default_factory=list)
    credible_masses: list[float] = field(default_factory=list)
    true_masses: list[float] = field(default_factory=list)
    symmetric_masses: list[float] = field(default_factory=list)

    @property
    def n(self) -> int:
        """The number of images."""
        return len(self.log_likelihoods)

    @property
    def mean_ll(self) -> float:
        """meanLL of this object."""
        return mean_ll(self.log_likelihoods)

    @property
    def spread_deg(self) -> float:
        """Mean spread, degrees."""
        return math.degrees(sum(self.spreads) / len(self.spreads)) if self.spreads else float("nan")

    def coverage(self, levels: Sequence[float] = DEFAULT_LEVELS) -> dict[float, float]:
        """Coverage of the highest-density regions at each level."""
        return coverage(self.credible_masses, levels)

    def mean_ll_interval(self, *, draws: int = DRAWS, seed: int = 0) -> Interval:
        """meanLL with its bootstrap 95 % interval (this object's crops resampled)."""
        return grouped_mean_interval({self.name: self.log_likelihoods}, draws=draws, seed=seed)

    def spread_interval(self, *, draws: int = DRAWS, seed: int = 0) -> Interval:
        """Mean spread in degrees with its bootstrap 95 % interval."""
        degrees = [math.degrees(s) for s in self.spreads]
        return grouped_mean_interval({self.name: degrees}, draws=draws, seed=seed)

    def coverage_intervals(self, levels: Sequence[float] = DEFAULT_LEVELS, *, draws: int = DRAWS,
                           seed: int = 0) -> dict[float, Interval]:
        """level -> the coverage of its region with a bootstrap 95 % interval."""
        return {a: grouped_mean_interval({self.name: _inside(self.credible_masses, a)}, draws=draws,
                                         seed=seed) for a in check_levels(levels)}

    def add(self, dist, case: EvalCase, generator: torch.Generator | None = None) -> None:
        """Score one image: append the numbers of ``dist`` (its rotation distribution) at ``case``'s truth."""
        self.score(dist, case.R, case.symmetries, generator)

    def score(self, dist, R, symmetries: torch.Tensor | None = None,
              generator: torch.Generator | None = None) -> None:
        """Score one image from its distribution and true rotation ``R`` ``(3, 3)`` (any method's:
        Ki-Pode's through :meth:`add`, IPDF's from :func:`kipode.baselines.ipdf.evaluate_ipdf`).

        Args:
            dist: the image's ``RotationDistribution``.
            R: ``(3, 3)`` the true rotation ``cam_R_obj``.
            symmetries: ``(S, 3, 3)`` the object's symmetries (identity first), or ``None``.
            generator: for the tie-breaking draw of the credible mass.
        """
        R = as_tensor(R, "R").to(dist.grid.dtype)
        self.log_likelihoods.append(float(dist.log_likelihood(R)))
        self.spreads.append(float(dist.spread(R)))
        self.credible_masses.append(float(randomized_credible_mass(dist, R, generator=generator)))
        self.true_masses.append(float(symmetric_mass(dist, R, torch.eye(3, dtype=R.dtype)[None])))
        if _has_symmetry(symmetries):
            self.symmetric_masses.append(float(symmetric_mass(dist, R, symmetries)))


@dataclass
class EvaluationResult:
    """The outcome of the protocol on a set of cases.

    Attributes:
        recursion: the HEALPix level of the grid.
        approx: the approximation (``"coupled"``, ``"independent"``, a tau or a callable); ``None``
            for a method whose network gives the density itself (IPDF).
        levels: the credible levels of the coverage.
        objects: name -> :class:`ObjectResult`, in the order first seen.
        seconds: wall-clock time of computing the distributions.
        method: ``"kipode"`` (keypoint heatmaps and Eq. 4 / 6) or ``"ipdf"``
            (:mod:`kipode.baselines.ipdf`).
    """

    recursion: int
    approx: object
    levels: tuple[float, ...] = DEFAULT_LEVELS
    objects: dict[str, ObjectResult] = field(default_factory=dict)
    seconds: float = 0.0
    method: str = "kipode"

    @property
    def uniform_ll(self) -> float:
        """``-log(pi^2)``."""
        return LOG_UNIFORM

    @property
    def upper_bound(self) -> float:
        """``log(M / pi^2)`` of the grid."""
        return upper_bound(self.recursion)

    @property
    def mean_ll(self) -> float:
        """The mean over objects of their meanLLs (the paper's dataset score)."""
        return mean_ll_over_objects(self.per_object_mean_ll())

    def per_object_mean_ll(self) -> dict[str, float]:
        """name -> meanLL."""
        return {name: o.mean_ll for name, o in self.objects.items()}

    def coverage(self) -> dict[float, float]:
        """Coverage over all images of all objects, at each level."""
        return coverage([c for o in self.objects.values() for c in o.credible_masses], self.levels)

    def mean_ll_interval(self, *, draws: int = DRAWS, seed: int = 0) -> Interval:
        """The dataset's meanLL (the mean over objects) with its bootstrap 95 % interval, the crops
        resampled within each object."""
        return grouped_mean_interval({n: o.log_likelihoods for n, o in self.objects.items()}, draws=draws,
                                     seed=seed)

    def coverage_intervals(self, *, draws: int = DRAWS, seed: int = 0) -> dict[float, Interval]:
        """level -> the coverage over all crops (pooled, as :meth:`coverage`) with its interval."""
        return {a: grouped_mean_interval({n: _inside(o.credible_masses, a) for n, o in self.objects.items()},
                                         pooled=True, draws=draws, seed=seed)
                for a in self.levels}

    def to_json(self, *, crops: bool = False) -> dict:
        """The JSON of ``evaluate --json``: ``{"method", "recursion", "uniform_ll", "upper_bound"}`` and
        the fields of :func:`result_fields` (``"mean_ll"``, ``"mean_ll_ci"``, ``"coverage"``,
        ``"coverage_ci"``, ``"spread_deg"``, ``"spread_deg_ci"``, ``"objects"`` with the same per
        object and ``"n"``; with ``crops=True`` also ``"crops"``: every crop's values)."""
        return {
            "method": self.method,
            "recursion": int(self.recursion),
            "uniform_ll": float(self.uniform_ll),
            "upper_bound": float(self.upper_bound),
            **result_fields(self, crops=crops),
        }

    def _source(self) -> str:
        if self.approx is None:
            return f"method {self.method} (the network's own density)"
        return f"approx {getattr(self.approx, 'name', self.approx)}"

    def table(self) -> str:
        """A plain-text per-object table beside the uniform baseline and the upper bound."""
        cov_head = "".join(f"  cov{level_key(a):<5}" for a in self.levels)
        lines = [
            f"HEALPix recursion {self.recursion} (M = {grid_size(self.recursion)}), "
            f"{self._source()}; uniform {self.uniform_ll:.3f}, "
            f"upper bound {self.upper_bound:.3f}",
            f"{'object':<12}{'n':>4}{'meanLL':>9}{'spread_deg':>11}{cov_head}"
            f"{'  true mass':>11}{'  sym mass':>10}   meanLL 95 % interval",
        ]
        for name, o in self.objects.items():
            cov = "".join(f"  {c:8.2f}" for c in o.coverage(self.levels).values())
            tm = sum(o.true_masses) / len(o.true_masses) if o.true_masses else float("nan")
            sms = o.symmetric_masses
            sm = f"{sum(sms) / len(sms):10.3f}" if sms else f"{'-':>10}"
            flag = " *" if o.mean_ll < self.uniform_ll else ""
            iv = o.mean_ll_interval()
            lines.append(f"{name:<12}{o.n:>4}{o.mean_ll:9.3f}{o.spread_deg:11.1f}{cov}{tm:11.3f}{sm}"
                         f"   [{iv.lo:.2f}, {iv.hi:.2f}]{flag}")
        total = "".join(f"  {c:8.2f}" for c in self.coverage().values())
        iv = self.mean_ll_interval()
        lines.append(f"{'all objects':<12}{sum(o.n for o in self.objects.values()):>4}{self.mean_ll:9.3f}"
                     f"{'':11}{total}{'':21}   [{iv.lo:.2f}, {iv.hi:.2f}]")
        lines.append(f"{'uniform':<12}{'':4}{self.uniform_ll:9.3f}")
        lines.append(f"{'upper bound':<12}{'':4}{self.upper_bound:9.3f}")
        if any(o.mean_ll < self.uniform_ll for o in self.objects.values()):
            lines.append("* below the uniform distribution")
        return "\n".join(lines)


def _inside(credible_masses: Sequence[float], level: float) -> list[float]:
    """1.0 where the truth lies inside the ``level`` region (credible mass <= level), else 0.0: the
    per-crop values whose mean is :func:`coverage`."""
    return [1.0 if c <= level else 0.0 for c in credible_masses]


def result_fields(result: EvaluationResult, *, crops: bool = False, draws: int = DRAWS,
                  seed: int = 0) -> dict:
    """The numbers of a result with their bootstrap 95 % intervals, as kipode's JSON writes them.

    ``{"mean_ll", "mean_ll_ci", "coverage": {"0.5", ...}, "coverage_ci": {"0.5": [lo, hi], ...},
    "spread_deg", "spread_deg_ci", "objects": {name: {"n", and the same fields}}}``; the dataset's
    ``mean_ll`` and ``spread_deg`` are means over objects, its coverage pools the crops. With
    ``crops=True`` also ``"crops": {name: {"log_likelihood": [...], "credible_mass": [...],
    "spread_deg": [...]}}``. The intervals resample the crops within objects from ``seed``.
    """
    def block(mean: Interval, spread: Interval, cov: dict[float, Interval]) -> dict:
        return {"mean_ll": float(mean.estimate), "mean_ll_ci": mean.to_json(),
                "coverage": {level_key(a): float(c.estimate) for a, c in cov.items()},
                "coverage_ci": {level_key(a): c.to_json() for a, c in cov.items()},
                "spread_deg": float(spread.estimate), "spread_deg_ci": spread.to_json()}

    options = {"draws": draws, "seed": seed}
    spreads = {n: [math.degrees(s) for s in o.spreads] for n, o in result.objects.items()}
    out = block(result.mean_ll_interval(**options), grouped_mean_interval(spreads, **options),
                result.coverage_intervals(**options))
    out["objects"] = {
        name: {"n": int(o.n), **block(o.mean_ll_interval(**options), o.spread_interval(**options),
                                      o.coverage_intervals(result.levels, **options))}
        for name, o in result.objects.items()}
    if crops:
        out["crops"] = {name: {"log_likelihood": [float(x) for x in o.log_likelihoods],
                               "credible_mass": [float(x) for x in o.credible_masses],
                               "spread_deg": [math.degrees(x) for x in o.spreads]}
                        for name, o in result.objects.items()}
    return out


def paired_mean_ll(results: Mapping[str, EvaluationResult], *, draws: int = DRAWS, seed: int = 0) -> dict:
    """The paired meanLL differences of results on the same crops: ``{"A - B": {"mean", "ci"}}`` for
    every pair, ``A`` given before ``B``; a difference is a finding only when ``ci`` excludes 0.

    Raises:
        ValueError: two results do not hold the same objects with the same numbers of crops.
    """
    names = list(results)
    out = {}
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            iv = paired_difference({n: o.log_likelihoods for n, o in results[a].objects.items()},
                                   {n: o.log_likelihoods for n, o in results[b].objects.items()},
                                   draws=draws, seed=seed)
            out[f"{a} - {b}"] = {"mean": float(iv.estimate), "ci": iv.to_json()}
    return out


def paired_from_json(a: Mapping, b: Mapping, *, draws: int = DRAWS, seed: int = 0) -> dict:
    """The paired meanLL difference ``A - B`` of two ``evaluate --json ... --crops`` results on the
    same crops (two methods, say), overall and per object: ``{"mean", "ci", "objects": {name:
    {"mean", "ci"}}}``.

    Raises:
        ValueError: a result lacks its ``"crops"`` (run ``evaluate`` with ``--crops``), or the two
            hold other objects or other numbers of crops.
    """
    for name, js in (("a", a), ("b", b)):
        if "crops" not in js:
            raise ValueError(f"{name}: the JSON has no 'crops'; write it with `evaluate --json OUT --crops`")
    per_a = {o: v["log_likelihood"] for o, v in a["crops"].items()}
    per_b = {o: v["log_likelihood"] for o, v in b["crops"].items()}
    overall = paired_difference(per_a, per_b, draws=draws, seed=seed)
    objects = {o: paired_difference({o: per_a[o]}, {o: per_b[o]}, draws=draws, seed=seed) for o in per_a}
    return {"mean": overall.estimate, "ci": overall.to_json(),
            "objects": {o: {"mean": iv.estimate, "ci": iv.to_json()} for o, iv in objects.items()}}


def _has_symmetry(S: torch.Tensor | None) -> bool:
    return S is not None and S.shape[0] > 1


@dataclass
class EvalCase:
    """One test crop, everything the metric needs.

    Attributes:
        name: the object's name (the results are grouped by it).
        log_heatmaps: ``(N, r, r)`` log marginals of the keypoints.
        keypoints: ``(N, 3)`` object-frame keypoints, metres.
        K: ``(3, 3)`` intrinsics of the crop.
        t_est: ``(3,)`` the position estimate the translation grid is centred on, metres.
        R: ``(3, 3)`` the true rotation ``cam_R_obj``.
        t: ``(3,)`` the true translation, metres.
        symmetries: ``(S, 3, 3)`` the object's symmetries (identity first), or ``None``.
        visibility: ``(N,)`` bool, each keypoint visible, where the data knows it, or ``None``.
    """

    name: str
    log_heatmaps: torch.Tensor
    keypoints: torch.Tensor
    K: torch.Tensor
    t_est: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    symmetries: torch.Tensor | None = None
    visibility: torch.Tensor | None = None

    def context(self) -> CropContext:
        """What a per-crop approximation may read of this crop
        (:class:`kipode.approximations.CropContext`)."""
        return CropContext(self.log_heatmaps, self.keypoints, self.K, self.symmetries, self.visibility,
                           self.name)
