"""The paper's evaluation protocol: the distributions of the cases, scored by the metrics.

One direction through evaluation: :mod:`kipode.metrics` (meanLL, coverage, spread and their
results) < :mod:`kipode.cases` and :mod:`kipode.oracle` < this protocol < the comparison
(:mod:`kipode.compare`, :func:`kipode.calibration.fit_tau`) < the pipeline
(:func:`kipode.pipeline.run_evaluation`). The metrics are re-exported here.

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
  Eq. 6, independent Eq. 4, a temperature ``tau`` in between, any :mod:`kipode.approximations` rule);
* approximations side by side on the same cached heatmaps, with the KL to an exact answer where
  one exists (:func:`kipode.compare.compare_approximations`, a layer above);
* a symmetry-aware reading: the mass on the cells of all symmetric equivalents of the truth
  (:func:`symmetric_mass`), beside the mass of the one true cell;
* the spread (IPDF's expected angular error of the distribution around the truth).

The protocol runs over *cases*: one :class:`EvalCase` per test crop (its log-heatmaps from a
model or the ideal network of :mod:`kipode.oracle`, keypoints, crop intrinsics, position
estimate and true pose). :func:`make_cases` builds them from a crop dataset, :func:`evaluate_cases`
turns them into an :class:`EvaluationResult` (``to_json()`` gives the command line's JSON), and
:func:`recursion_sweep` repeats the metric over recursions, coarse-to-fine above recursion 3.
:func:`evaluate_model` strings it together; ``python -m kipode evaluate`` runs the pipeline
(:mod:`kipode.pipeline`) and :mod:`kipode.data.testset` makes its synthetic test sets.

Example:
    >>> round(uniform_ll(), 4), [round(upper_bound(s), 1) for s in (2, 3, 4, 5)]
    (-2.2895, [6.1, 8.2, 10.3, 12.4])
"""

from __future__ import annotations

import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
from tqdm.auto import tqdm

from kipode.approximations import Approximation, parse_approximation
from kipode.cases import EvalCase, make_cases
from kipode.checkpoint import keypoints_from_meta, names_from_meta
from kipode.distribution import refined_rotation_distribution, rotation_distribution
from kipode.keypoints import default_keypoints
from kipode.likelihood import COUPLED
from kipode.metrics import (
    DEFAULT_LEVELS,
    EvaluationResult,
    ObjectResult,
    check_levels,
    mean_ll,
    mean_ll_over_objects,
    mean_ll_per_object,
    symmetric_mass,
    uniform_ll,
    upper_bound,
)
from kipode.objects import procedural_names
from kipode.so3 import check_recursion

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
    "DENSE_MAX_RECURSION",
]

#: Recursions above this use the coarse-to-fine path (the dense grid gets too large on a CPU).
DENSE_MAX_RECURSION = 3


# ----------------------------------------------------------------------------- the protocol


def rotation_distribution_for(case: EvalCase, recursion: int, approx: Approximation = COUPLED, *,
                              dense_max: int = DENSE_MAX_RECURSION, coarse_recursion: int | None = None,
                              true_position: bool = False, translation_steps: int = 11):
    """The rotation distribution of one case: dense up to ``dense_max``, coarse-to-fine above.

    Args:
        case: the test crop.
        recursion: HEALPix level of the grid.
        approx: an :class:`kipode.approximations.Approximation` (default Eq. 6); it sees the case's
            :class:`kipode.approximations.CropContext` (:meth:`EvalCase.context`).
        dense_max: the highest level computed densely.
        coarse_recursion: the coarse level of the coarse-to-fine path (default ``dense_max``,
            at most ``recursion - 1``).
        true_position: centre the translation grid on the true position instead of the estimate
            (the paper's recursion study uses the ground-truth position).
        translation_steps: translation grid points per image axis over 10 mm (the paper: 11).

    Returns:
        A ``RotationDistribution``.
    """
    recursion = check_recursion(recursion)
    approx = parse_approximation(approx)
    t_centre = case.t if true_position else case.t_est
    context = case.context()
    if recursion <= dense_max:
        return rotation_distribution(case.log_heatmaps, case.keypoints, case.K, t_centre,
                                     recursion=recursion, approx=approx, translation_steps=translation_steps,
                                     context=context)
    coarse = min(dense_max if coarse_recursion is None else coarse_recursion, recursion - 1)
    return refined_rotation_distribution(case.log_heatmaps, case.keypoints, case.K, t_centre,
                                         recursion=recursion, coarse_recursion=coarse, approx=approx,
                                         translation_steps=translation_steps, context=context)


def evaluate_cases(
    cases: Sequence[EvalCase],
    *,
    recursion: int = 3,
    approx: Approximation = COUPLED,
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
            (:func:`kipode.approximations.parse_approximation`).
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
    approx = parse_approximation(approx)
    levels = check_levels(levels)
    result = EvaluationResult(recursion=recursion, approx=approx, levels=levels)
    gen = torch.Generator().manual_seed(int(seed))
    start = time.perf_counter()
    bar = tqdm(cases, desc=f"distributions (recursion {recursion}, {approx.name})",
               disable=not progress, unit="img", file=sys.stderr)
    for case in bar:
        dist = rotation_distribution_for(case, recursion, approx, dense_max=dense_max,
                                         true_position=true_position, translation_steps=translation_steps)
        result.objects.setdefault(case.name, ObjectResult(case.name)).add(dist, case, gen)
    result.seconds = time.perf_counter() - start
    return result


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
        ``{parse_approximation(method).name: {level: coverage}}``, in the order of ``methods``.
    """
    out: dict[str, dict[float, float]] = {}
    for m in methods:
        res = evaluate_cases(cases, recursion=recursion, approx=m, levels=levels, seed=seed,
                             translation_steps=translation_steps, progress=progress)
        out[parse_approximation(m).name] = res.coverage()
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
    approx: Approximation = COUPLED,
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
    approx: Approximation = COUPLED,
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
    if keypoints is None:
        keypoints = keypoints_from_meta(meta) if meta is not None else default_keypoints()
    names = {**procedural_names(), **names_from_meta(meta)}
    cases = make_cases(dataset, keypoints, model=model, images_per_object=images_per_object,
                       oracle_sigma=oracle_sigma, names=names, progress=progress)
    return evaluate_cases(cases, recursion=recursion, approx=approx, levels=levels, seed=seed,
                          translation_steps=translation_steps, progress=progress)
