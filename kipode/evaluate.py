"""The paper's evaluation protocol and its metrics: meanLL, calibration, recursion sweeps.

The paper's metric (section 4). For each test image, the rotation distribution is computed on
the HEALPix grid of recursion ``s`` (``M = 72 * 8**s`` cells) and read at the grid cell nearest
to the true rotation: its log density w.r.t. the SO(3) measure of volume ``pi^2``. The meanLL
of an object averages these over its images; the dataset's score averages the objects'
meanLLs. Two references frame every number:

* the uniform distribution scores ``-log(pi^2) = -2.29`` (:func:`uniform_ll`);
* all mass on the true cell scores ``log(M / pi^2)`` (:func:`upper_bound`): 6.1, 8.2, 10.3,
  12.4 for recursions 2-5.

What the paper left out, kipode measures beside it:

* calibration -- the fraction of images whose true rotation lies inside the highest-density
  region of mass 0.5 / 0.9 / 0.95 (:mod:`kipode.calibration`), per approximation (coupled
  Eq. 6, independent Eq. 4, a temperature ``tau`` in between, any callable);
* approximations side by side on the same cached heatmaps, with the KL to an exact answer where
  one exists (:func:`compare_approximations`, in :mod:`kipode.compare`);
* a symmetry-aware reading: the mass on the cells of all symmetric equivalents of the truth
  (:func:`symmetric_mass`), beside the mass of the one true cell;
* the spread (IPDF's expected angular error of the distribution around the truth).

The protocol runs over *cases*: one :class:`EvalCase` per test crop (its log-heatmaps from a
model or the ideal network of :mod:`kipode.oracle`, keypoints, crop intrinsics, position
estimate and true pose). :func:`make_cases` builds them from a crop dataset, :func:`evaluate_cases`
turns them into an :class:`EvaluationResult` (``to_json()`` gives the command line's JSON), and
:func:`recursion_sweep` repeats the metric over recursions, coarse-to-fine above recursion 3.
:func:`evaluate_model` strings it together; ``python -m kipode evaluate`` (:mod:`kipode.cli.evaluate`)
is its command line and :mod:`kipode.data.testset` makes its synthetic test sets.

Example:
    >>> round(uniform_ll(), 4), [round(upper_bound(s), 1) for s in (2, 3, 4, 5)]
    (-2.2895, [6.1, 8.2, 10.3, 12.4])
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import torch
from tqdm.auto import tqdm

from kipode._checks import as_tensor, check_finite, check_shape, flatten_batch_dims
from kipode.calibration import (
    DEFAULT_LEVELS,
    check_levels,
    coverage,
    level_key,
    nearest_cells,
    randomized_credible_mass,
)
from kipode.cases import EvalCase, make_cases
from kipode.distribution import LOG_UNIFORM, log_density_bound
from kipode.likelihood import approx_label, parse_approx
from kipode.so3 import check_recursion, grid_size

__all__ = [
    "EvalCase",
    "make_cases",
    "uniform_ll",
    "upper_bound",
    "mean_ll",
    "mean_ll_per_object",
    "mean_ll_over_objects",
    "symmetric_mass",
    "ObjectResult",
    "EvaluationResult",
    "RecursionSweep",
    "rotation_distribution_for",
    "evaluate_cases",
    "calibration_by_method",
    "recursion_sweep",
    "evaluate_model",
    "compare_approximations",
    "DENSE_MAX_RECURSION",
]

#: Recursions above this use the coarse-to-fine path (the dense grid gets too large on a CPU).
DENSE_MAX_RECURSION = 3


# ----------------------------------------------------------------------------- pure metrics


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


# ----------------------------------------------------------------------------- the protocol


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

    def to_json(self) -> dict:
        """The JSON of ``evaluate --json``: ``{"method", "recursion", "uniform_ll", "upper_bound", "mean_ll",
        "objects": {name: {"mean_ll", "n", "spread_deg", "coverage": {"0.5", "0.9", "0.95"}}}}``."""
        return {
            "method": self.method,
            "recursion": int(self.recursion),
            "uniform_ll": float(self.uniform_ll),
            "upper_bound": float(self.upper_bound),
            "mean_ll": float(self.mean_ll),
            "objects": {
                name: {
                    "mean_ll": float(o.mean_ll),
                    "n": int(o.n),
                    "spread_deg": float(o.spread_deg),
                    "coverage": {level_key(a): float(c) for a, c in o.coverage(self.levels).items()},
                }
                for name, o in self.objects.items()
            },
        }

    def _source(self) -> str:
        if self.approx is None:
            return f"method {self.method} (the network's own density)"
        return f"approx {approx_label(self.approx)}"

    def table(self) -> str:
        """A plain-text per-object table beside the uniform baseline and the upper bound."""
        cov_head = "".join(f"  cov{level_key(a):<5}" for a in self.levels)
        lines = [
            f"HEALPix recursion {self.recursion} (M = {grid_size(self.recursion)}), "
            f"{self._source()}; uniform {self.uniform_ll:.3f}, "
            f"upper bound {self.upper_bound:.3f}",
            f"{'object':<12}{'n':>4}{'meanLL':>9}{'spread_deg':>11}{cov_head}"
            f"{'  true mass':>11}{'  sym mass':>10}",
        ]
        for name, o in self.objects.items():
            cov = "".join(f"  {c:8.2f}" for c in o.coverage(self.levels).values())
            tm = sum(o.true_masses) / len(o.true_masses) if o.true_masses else float("nan")
            sms = o.symmetric_masses
            sm = f"{sum(sms) / len(sms):10.3f}" if sms else f"{'-':>10}"
            flag = " *" if o.mean_ll < self.uniform_ll else ""
            lines.append(f"{name:<12}{o.n:>4}{o.mean_ll:9.3f}{o.spread_deg:11.1f}{cov}{tm:11.3f}{sm}{flag}")
        total = "".join(f"  {c:8.2f}" for c in self.coverage().values())
        lines.append(f"{'all objects':<12}{sum(o.n for o in self.objects.values()):>4}{self.mean_ll:9.3f}"
                     f"{'':11}{total}")
        lines.append(f"{'uniform':<12}{'':4}{self.uniform_ll:9.3f}")
        lines.append(f"{'upper bound':<12}{'':4}{self.upper_bound:9.3f}")
        if any(o.mean_ll < self.uniform_ll for o in self.objects.values()):
            lines.append("* below the uniform distribution")
        return "\n".join(lines)


def rotation_distribution_for(case: EvalCase, recursion: int, approx="coupled", *,
                              dense_max: int = DENSE_MAX_RECURSION, coarse_recursion: int | None = None,
                              true_position: bool = False, translation_steps: int = 11):
    """The rotation distribution of one case: dense up to ``dense_max``, coarse-to-fine above.

    Args:
        case: the test crop.
        recursion: HEALPix level of the grid.
        approx: ``"coupled"``, ``"independent"``, tau, ``"robust"`` or a callable.
        dense_max: the highest level computed densely.
        coarse_recursion: the coarse level of the coarse-to-fine path (default ``dense_max``,
            at most ``recursion - 1``).
        true_position: centre the translation grid on the true position instead of the estimate
            (the paper's recursion study uses the ground-truth position).
        translation_steps: translation grid points per image axis over 10 mm (the paper: 11).

    Returns:
        A ``RotationDistribution``.
    """
    from kipode.distribution import refined_rotation_distribution, rotation_distribution

    recursion = check_recursion(recursion)
    approx = parse_approx(approx)
    t_centre = case.t if true_position else case.t_est
    if recursion <= dense_max:
        return rotation_distribution(case.log_heatmaps, case.keypoints, case.K, t_centre,
                                     recursion=recursion, approx=approx, translation_steps=translation_steps)
    coarse = min(dense_max if coarse_recursion is None else coarse_recursion, recursion - 1)
    return refined_rotation_distribution(case.log_heatmaps, case.keypoints, case.K, t_centre,
                                         recursion=recursion, coarse_recursion=coarse, approx=approx,
                                         translation_steps=translation_steps)


def _has_symmetry(S: torch.Tensor | None) -> bool:
    return S is not None and S.shape[0] > 1


def evaluate_cases(
    cases: Sequence[EvalCase],
    *,
    recursion: int = 3,
    approx="coupled",
    levels: Sequence[float] = DEFAULT_LEVELS,
    seed: int = 0,
    dense_max: int = DENSE_MAX_RECURSION,
    true_position: bool = False,
    translation_steps: int = 11,
    progress: bool = True,
) -> EvaluationResult:
    """Run the paper's metric, calibration and the symmetric reading over cases.

    For each case: the rotation distribution at ``recursion`` (coarse-to-fine above
    ``dense_max``), its log density at the true rotation's nearest cell, its spread, the
    randomised credible mass of the truth (ties broken by a generator seeded with ``seed``),
    the mass of the true cell and, for symmetric objects, the mass on all equivalents.

    Args:
        cases: the test crops.
        recursion: HEALPix level of the grid.
        approx: ``"coupled"`` (Eq. 6), ``"independent"`` (Eq. 4), tau, ``"robust"`` or a callable
            (:func:`kipode.likelihood.parse_approx`).
        levels: credible levels of the coverage.
        seed: seed of the tie-breaking draws.
        dense_max: highest level computed densely.
        true_position: centre the translation grid on the true position.
        translation_steps: translation grid points per image axis (the paper: 11).
        progress: show a tqdm bar.

    Returns:
        An :class:`EvaluationResult`.
    """
    if len(cases) == 0:
        raise ValueError("cases: empty, nothing to evaluate")
    recursion = check_recursion(recursion)
    approx = parse_approx(approx)
    levels = check_levels(levels)
    result = EvaluationResult(recursion=recursion, approx=approx, levels=levels)
    gen = torch.Generator().manual_seed(int(seed))
    start = time.perf_counter()
    bar = tqdm(cases, desc=f"distributions (recursion {recursion}, {approx_label(approx)})",
               disable=not progress, unit="img", file=sys.stderr)
    for case in bar:
        dist = rotation_distribution_for(case, recursion, approx, dense_max=dense_max,
                                         true_position=true_position, translation_steps=translation_steps)
        result.objects.setdefault(case.name, ObjectResult(case.name)).add(dist, case, gen)
    result.seconds = time.perf_counter() - start
    return result


def compare_approximations(cases: Sequence[EvalCase], approximations: Sequence = ("coupled", "independent"),
                           **kwargs):
    """Approximations side by side on the same cases (:func:`kipode.compare.compare_approximations`).

    Each approximation re-scores the cases' cached heatmaps; with ``exact=`` the KL to the exact
    answer, with ``"calibrated"`` a tau fitted on ``calibration_cases``. Keywords as there.
    """
    from kipode.compare import compare_approximations as compare  # kipode.compare imports this module

    return compare(cases, approximations, **kwargs)


def calibration_by_method(
    cases: Sequence[EvalCase],
    methods: Sequence = ("coupled", "independent"),
    *,
    recursion: int = 3,
    levels: Sequence[float] = DEFAULT_LEVELS,
    seed: int = 0,
    translation_steps: int = 11,
    progress: bool = True,
) -> dict[str, dict[float, float]]:
    """Coverage at each credible level for several approximations (the reliability diagram's data).

    Args:
        cases: the test crops.
        methods: approximations: ``"coupled"``, ``"independent"``, taus (1 = independent,
            N = coupled), callables.
        recursion: HEALPix level.
        levels: credible levels.
        seed: seed of the tie-breaking draws (the same for each method).
        translation_steps: translation grid points per image axis (the paper: 11).
        progress: show tqdm bars.

    Returns:
        ``{approx_label(method): {level: coverage}}``, in the order of ``methods``.
    """
    out: dict[str, dict[float, float]] = {}
    for m in methods:
        res = evaluate_cases(cases, recursion=recursion, approx=m, levels=levels, seed=seed,
                             translation_steps=translation_steps, progress=progress)
        out[approx_label(m)] = res.coverage()
    return out


@dataclass
class RecursionSweep:
    """meanLL against the HEALPix level (the paper's recursion figure).

    Attributes:
        recursions: the levels.
        mean_ll: the dataset's meanLL at each level.
        upper_bound: ``log(M / pi^2)`` at each level.
        per_object: name -> meanLL at each level.
        seconds: wall-clock seconds spent at each level.
    """

    recursions: list[int]
    mean_ll: list[float]
    upper_bound: list[float]
    per_object: dict[str, list[float]]
    seconds: list[float]


def recursion_sweep(
    cases: Sequence[EvalCase],
    recursions: Sequence[int] = (2, 3, 4, 5),
    *,
    approx="coupled",
    dense_max: int = DENSE_MAX_RECURSION,
    true_position: bool = True,
    translation_steps: int = 11,
    progress: bool = True,
) -> RecursionSweep:
    """meanLL over recursions, dense up to ``dense_max`` and coarse-to-fine above.

    The paper's study uses the ground-truth crop and position (``true_position=True``: the
    translation grid is centred on the true position; pass cases made with a crop dataset
    without position noise to match it fully).

    Args:
        cases: the test crops.
        recursions: the HEALPix levels.
        approx: the approximation.
        dense_max: highest level computed densely.
        true_position: centre the translation grid on the true position.
        translation_steps: translation grid points per image axis (the paper: 11).
        progress: show tqdm bars.

    Returns:
        A :class:`RecursionSweep`.
    """
    rs = [check_recursion(int(r)) for r in recursions]
    if not rs:
        raise ValueError("recursions: empty")
    means, per_object, secs = [], {}, []
    for r in rs:
        res = evaluate_cases(cases, recursion=r, approx=approx, dense_max=dense_max,
                             true_position=true_position, translation_steps=translation_steps,
                             progress=progress)
        means.append(res.mean_ll)
        secs.append(res.seconds)
        for name, v in res.per_object_mean_ll().items():
            per_object.setdefault(name, []).append(v)
    return RecursionSweep(rs, means, [upper_bound(r) for r in rs], per_object, secs)


# ----------------------------------------------------------------------------- models


def evaluate_model(
    model,
    meta: Mapping | None,
    dataset,
    *,
    images_per_object: int = 20,
    recursion: int = 3,
    approx="coupled",
    levels: Sequence[float] = DEFAULT_LEVELS,
    seed: int = 0,
    keypoints: Mapping[int, torch.Tensor] | None = None,
    oracle_sigma: float = 1.0,
    translation_steps: int = 11,
    progress: bool = True,
) -> EvaluationResult:
    """The paper's protocol for a model (or the oracle) on a crop dataset.

    Args:
        model: a ``KeypointUNet``, or ``None`` for the oracle's Gaussian heatmaps.
        meta: the checkpoint's metadata (its keypoints per object are used), or ``None``.
        dataset: crop items (``kipode.data.crops.CropDataset``).
        images_per_object: at most this many images of each object.
        recursion: HEALPix level (coarse-to-fine above 3).
        approx: the approximation.
        levels: credible levels of the coverage.
        seed: seed of the tie-breaking draws.
        keypoints: obj_id -> ``(N, 3)``; by default the ones in ``meta``, else the
            procedural objects' furthest-point keypoints (:func:`kipode.keypoints.default_keypoints`).
        oracle_sigma: width of the oracle's Gaussians, pixels (``model=None`` only).
        translation_steps: translation grid points per image axis (the paper: 11).
        progress: show tqdm bars.

    Returns:
        An :class:`EvaluationResult`.
    """
    from kipode.checkpoint import keypoints_from_meta, names_from_meta
    from kipode.keypoints import default_keypoints
    from kipode.objects import procedural_names

    if keypoints is None:
        keypoints = keypoints_from_meta(meta) if meta is not None else default_keypoints()
    names = {**procedural_names(), **names_from_meta(meta)}
    cases = make_cases(dataset, keypoints, model=model, images_per_object=images_per_object,
                       oracle_sigma=oracle_sigma, names=names, progress=progress)
    return evaluate_cases(cases, recursion=recursion, approx=approx, levels=levels, seed=seed,
                          translation_steps=translation_steps, progress=progress)
