"""The paper's evaluation protocol, calibration, recursion sweeps and the ``evaluate`` command.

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
  Eq. 6, independent Eq. 4, a temperature ``tau`` in between);
* a symmetry-aware reading: the mass on the cells of all symmetric equivalents of the truth
  (:func:`symmetric_mass`), beside the mass of the one true cell;
* the spread (IPDF's expected angular error of the distribution around the truth).

The protocol runs over *cases*: one :class:`EvalCase` per test crop (its log-heatmaps from a
model or the :func:`oracle_log_heatmaps`, keypoints, crop intrinsics, position estimate and
true pose). :func:`make_cases` builds them from a crop dataset, :func:`evaluate_cases` turns
them into an :class:`EvaluationResult` (``to_json()`` gives the issue's schema), and
:func:`recursion_sweep` repeats the metric over recursions, coarse-to-fine above
recursion 3. :func:`evaluate_model` strings it together, and ``python -m kipode evaluate``
is its command line.

Example:
    >>> round(uniform_ll(), 4), [round(upper_bound(s), 1) for s in (2, 3, 4, 5)]
    (-2.2895, [6.1, 8.2, 10.3, 12.4])
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tqdm.auto import tqdm

from kipode._checks import as_tensor, check_finite, check_shape, flatten_batch_dims
from kipode.calibration import DEFAULT_LEVELS, check_levels, coverage, level_key, randomized_credible_mass
from kipode.distribution import LOG_UNIFORM, log_density_bound
from kipode.so3 import grid_size

__all__ = [
    "UNIFORM_LL",
    "uniform_ll",
    "grid_size",
    "upper_bound",
    "mean_ll",
    "mean_ll_per_object",
    "mean_ll_over_objects",
    "coverage",
    "symmetric_mass",
    "oracle_log_heatmaps",
    "symmetric_oracle_log_heatmaps",
    "parse_approx",
    "approx_label",
    "EvalCase",
    "ObjectResult",
    "EvaluationResult",
    "RecursionSweep",
    "rotation_distribution_for",
    "evaluate_cases",
    "calibration_by_method",
    "recursion_sweep",
    "make_cases",
    "evaluate_model",
    "synthetic_test_set",
    "default_keypoints",
    "TEST_SEED_OFFSET",
    "DENSE_MAX_RECURSION",
    "add_cli_arguments",
    "run_cli",
]

UNIFORM_LL = LOG_UNIFORM
#: Recursions above this use the coarse-to-fine path (the dense grid gets too large on a CPU).
DENSE_MAX_RECURSION = 3


# ----------------------------------------------------------------------------- pure metrics


def uniform_ll() -> float:
    """The log density of the uniform distribution on SO(3): ``-log(pi^2) = -2.2895``."""
    return UNIFORM_LL


def _check_recursion(recursion) -> int:
    if isinstance(recursion, bool) or not isinstance(recursion, int) or recursion < 0:
        raise ValueError(f"recursion: must be a non-negative int (a HEALPix level), got {recursion!r}")
    return recursion


def upper_bound(recursion: int) -> float:
    """The largest log density a grid can give: all mass on one cell, ``log(M / pi^2)``
    (:func:`kipode.distribution.log_density_bound`).

    Example:
        >>> round(upper_bound(3), 3)
        8.226
    """
    return log_density_bound(_check_recursion(recursion))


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


def _grid_nearest(dist, R: torch.Tensor) -> torch.Tensor:
    """Nearest cells of ``dist``'s grid for rotations ``R`` (n, 3, 3)."""
    from kipode.calibration import _nearest_cells

    return _nearest_cells(dist, R)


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
    idx = _grid_nearest(dist, eq.reshape(-1, 3, 3)).reshape(eq.shape[:2])  # (n, S)
    mass = dist.mass.to(torch.float64)
    out = torch.stack([mass[torch.unique(row)].sum() for row in idx]) if len(idx) else mass.new_zeros(0)
    return out.clamp(0.0, 1.0).reshape(batch)  # (*,)


def oracle_log_heatmaps(keypoints_2d, size: int, sigma: float = 1.0) -> torch.Tensor:
    """Log-heatmaps of a perfect network: a Gaussian of width ``sigma`` at each true keypoint.

    ``log p(k_i = (u, v))`` is a log-softmax over the ``size x size`` pixels of
    ``-|(u, v) - k_i|^2 / (2 sigma^2)``, so every channel is normalised and finite everywhere
    (a keypoint outside the crop still gives a valid, off-centre heatmap). This is the
    training target's shape (sigma = 1 px, section 3.2), used where no trained model is
    at hand: the explorer's quick mode, smoke runs, and an "ideal network" reference.

    Args:
        keypoints_2d: projected keypoints in crop pixels ``(u, v)``, shape ``(*, N, 2)``.
        size: the crop side ``r`` in pixels.
        sigma: the Gaussian's standard deviation in pixels, positive.

    Returns:
        ``(*, N, r, r)`` log-heatmaps (``[..., i, v, u]``) in the dtype of ``keypoints_2d``
        (float32 for integer input).

    Example:
        >>> h = oracle_log_heatmaps(torch.tensor([[3.0, 5.0]]), size=8)
        >>> h.shape, tuple(int(i) for i in divmod(int(h[0].argmax()), 8))
        (torch.Size([1, 8, 8]), (5, 3))
        >>> round(float(h.exp().sum()), 4)
        1.0
    """
    kp = as_tensor(keypoints_2d, "keypoints_2d")
    if not kp.is_floating_point():
        kp = kp.to(torch.get_default_dtype())
    check_shape(kp, ("*", None, 2), "keypoints_2d")
    check_finite(kp, "keypoints_2d")
    if isinstance(size, bool) or not isinstance(size, int) or size < 1:
        raise ValueError(f"size: must be a positive int (the crop side in pixels), got {size!r}")
    if not (isinstance(sigma, (int, float)) and math.isfinite(sigma) and sigma > 0):
        raise ValueError(f"sigma: must be a positive number of pixels, got {sigma!r}")
    px = torch.arange(size, dtype=kp.dtype, device=kp.device)
    du = (px - kp[..., 0:1]) ** 2  # (*, N, r) over u
    dv = (px - kp[..., 1:2]) ** 2  # (*, N, r) over v
    logits = -(dv[..., :, None] + du[..., None, :]) / (2.0 * sigma**2)  # (*, N, r, r) [v, u]
    flat = logits.reshape(*logits.shape[:-2], size * size)
    return torch.log_softmax(flat, dim=-1).reshape(logits.shape)


def symmetric_oracle_log_heatmaps(keypoints, R, t, K, symmetries, size: int, sigma: float = 1.0,
                                  centre=None) -> torch.Tensor:
    """Log-heatmaps of a perfect network that cannot tell the symmetric poses apart.

    An object symmetry ``S`` makes the pose ``R S`` look exactly like ``R``, so a network honest
    to the image has, for keypoint ``i``, the equal mixture over the symmetries of Gaussians at
    the keypoint moved by each of them (the paper's Fig. 1: two peaks for the clamp, ellipses
    for a surface of revolution):

    ``p(k_i | I) = (1/|S|) sum_S N(k_i; proj(R (S (K_i - c) + c) + t), sigma^2)``,

    with ``c`` a point on the symmetry axes (``centre``). With the identity alone it equals
    :func:`oracle_log_heatmaps` at the true projections. Every channel is normalised (a mixture
    of normalised heatmaps).

    Args:
        keypoints: object-frame keypoints ``K_i``, metres, shape ``(N, 3)``.
        R: the true rotation ``cam_R_obj``, shape ``(3, 3)``.
        t: the true translation, metres, shape ``(3,)``.
        K: the crop's intrinsics, shape ``(3, 3)``.
        symmetries: the rotations ``S`` to mix over, identity included, shape ``(S, 3, 3)``
            (e.g. ``ObjectModel.symmetries()``; a continuous symmetry as its sampled turns).
        size: the crop side ``r`` in pixels.
        sigma: the Gaussians' width in pixels, positive.
        centre: a point ``c`` on the symmetry axes, object frame, metres, shape ``(3,)``
            (default: the origin, where kipode's procedural objects have their axes).

    Returns:
        ``(N, r, r)`` log-heatmaps (``[i, v, u]``) in the dtype of ``keypoints`` (float32 for
        integer input).

    Example:
        >>> K = torch.tensor([[100.0, 0, 16], [0, 100.0, 16], [0, 0, 1]], dtype=torch.float64)
        >>> half_turn = torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=torch.float64))
        >>> S = torch.stack([torch.eye(3, dtype=torch.float64), half_turn])
        >>> kp = torch.tensor([[0.05, 0.0, 0.0]], dtype=torch.float64)
        >>> h = symmetric_oracle_log_heatmaps(kp, torch.eye(3), torch.tensor([0.0, 0, 1]), K, S, size=32)
        >>> [round(float(h[0, 16, u].exp()), 3) for u in (11, 16, 21)]  # two peaks, 5 px either side
        [0.08, 0.0, 0.08]
    """
    from kipode.camera import project, transform_points

    kp = as_tensor(keypoints, "keypoints")
    if not kp.is_floating_point():
        kp = kp.to(torch.get_default_dtype())
    check_shape(kp, (None, 3), "keypoints")
    check_finite(kp, "keypoints")
    Rm = as_tensor(R, "R", dtype=kp.dtype)
    check_shape(Rm, (3, 3), "R")
    tv = as_tensor(t, "t", dtype=kp.dtype)
    check_shape(tv, (3,), "t")
    S = as_tensor(symmetries, "symmetries", dtype=kp.dtype)
    check_shape(S, (None, 3, 3), "symmetries")
    if S.shape[0] == 0:
        raise ValueError("symmetries: empty; pass at least the identity")
    c = kp.new_zeros(3) if centre is None else as_tensor(centre, "centre", dtype=kp.dtype)
    check_shape(c, (3,), "centre")
    moved = (kp - c) @ S.transpose(-1, -2) + c  # (S, N, 3): S (K_i - c) + c
    uv = project(transform_points(Rm, tv, moved), K)  # (S, N, 2) crop pixels
    log_h = oracle_log_heatmaps(uv, size, sigma)  # (S, N, r, r), each channel normalised
    return torch.logsumexp(log_h, dim=0) - math.log(S.shape[0])  # (N, r, r): the equal mixture


def parse_approx(value) -> str | float:
    """Read an approximation: ``"coupled"`` (Eq. 6), ``"independent"`` (Eq. 4) or a tau >= 1.

    Example:
        >>> parse_approx("coupled"), parse_approx("4"), parse_approx(2.5)
        ('coupled', 4.0, 2.5)
    """
    if isinstance(value, str):
        text = value.strip().lower()
        if text in ("coupled", "independent"):
            return text
        try:
            value = float(text.removeprefix("tau=").removeprefix("tau"))
        except ValueError as err:
            raise ValueError(f"approx: expected 'coupled', 'independent' or a number tau >= 1, "
                             f"got {value!r}") from err
    bad = isinstance(value, bool) or not isinstance(value, (int, float))
    if bad or not math.isfinite(value) or value <= 0:
        raise ValueError(f"approx: expected 'coupled', 'independent' or a positive number tau, got {value!r}")
    return float(value)


def approx_label(approx) -> str:
    """A short name of an approximation for tables and legends: ``'coupled'``, ``'tau=4'``."""
    approx = parse_approx(approx)
    return approx if isinstance(approx, str) else f"tau={approx:g}"


# ----------------------------------------------------------------------------- the protocol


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
    """

    name: str
    log_heatmaps: torch.Tensor
    keypoints: torch.Tensor
    K: torch.Tensor
    t_est: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    symmetries: torch.Tensor | None = None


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


@dataclass
class EvaluationResult:
    """The outcome of the protocol on a set of cases.

    Attributes:
        recursion: the HEALPix level of the grid.
        approx: the approximation (``"coupled"``, ``"independent"`` or tau).
        levels: the credible levels of the coverage.
        objects: name -> :class:`ObjectResult`, in the order first seen.
        seconds: wall-clock time of computing the distributions.
    """

    recursion: int
    approx: str | float
    levels: tuple[float, ...] = DEFAULT_LEVELS
    objects: dict[str, ObjectResult] = field(default_factory=dict)
    seconds: float = 0.0

    @property
    def uniform_ll(self) -> float:
        """``-log(pi^2)``."""
        return UNIFORM_LL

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
        """The issue's schema: ``{"recursion", "uniform_ll", "upper_bound", "mean_ll", "objects":
        {name: {"mean_ll", "n", "spread_deg", "coverage": {"0.5", "0.9", "0.95"}}}}``."""
        return {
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

    def table(self) -> str:
        """A plain-text per-object table beside the uniform baseline and the upper bound."""
        cov_head = "".join(f"  cov{level_key(a):<5}" for a in self.levels)
        lines = [
            f"HEALPix recursion {self.recursion} (M = {grid_size(self.recursion)}), "
            f"approx {approx_label(self.approx)}; uniform {self.uniform_ll:.3f}, "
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
        approx: ``"coupled"``, ``"independent"`` or tau.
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

    recursion = _check_recursion(recursion)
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
        approx: ``"coupled"`` (Eq. 6), ``"independent"`` (Eq. 4) or tau.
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
    recursion = _check_recursion(recursion)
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
        R = as_tensor(case.R, "R").to(dist.grid.dtype)
        o = result.objects.setdefault(case.name, ObjectResult(case.name))
        o.log_likelihoods.append(float(dist.log_likelihood(R)))
        o.spreads.append(float(dist.spread(R)))
        o.credible_masses.append(float(randomized_credible_mass(dist, R, generator=gen)))
        o.true_masses.append(float(symmetric_mass(dist, R, torch.eye(3, dtype=R.dtype)[None])))
        if _has_symmetry(case.symmetries):
            o.symmetric_masses.append(float(symmetric_mass(dist, R, case.symmetries)))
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
            N = coupled).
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
    rs = [_check_recursion(int(r)) for r in recursions]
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


# ----------------------------------------------------------------------------- datasets and models


def _object_names() -> dict[int, str]:
    from kipode.objects import OBJECT_NAMES

    return {i + 1: n for i, n in enumerate(OBJECT_NAMES)}


def _object_symmetries(names: Mapping[int, str], n_continuous: int | None = None) -> dict[int, torch.Tensor]:
    from kipode.objects import OBJECT_NAMES, make_object

    return {i: make_object(n).symmetries(n_continuous) for i, n in names.items() if n in OBJECT_NAMES}


#: Turns about a continuous symmetry axis in the symmetric oracle's mixture: 2 degree steps keep
#: its ellipses smooth (neighbouring Gaussians < 1 px apart on a 64 px crop).
ORACLE_TURNS = 180


def _oracle_mixtures() -> dict[int, torch.Tensor]:
    """obj_id -> the symmetries the CLI's symmetric oracle mixes over (symmetric objects only)."""
    return {i: S for i, S in _object_symmetries(_object_names(), ORACLE_TURNS).items() if S.shape[0] > 1}


def _item_value(item, key):
    if isinstance(item, Mapping):
        if key not in item:
            raise KeyError(f"dataset item: missing key {key!r}; has {sorted(item)}")
        return item[key]
    return getattr(item, key)


def make_cases(
    dataset: Iterable,
    keypoints: Mapping[int, torch.Tensor],
    *,
    model=None,
    images_per_object: int | None = None,
    oracle_sigma: float = 1.0,
    names: Mapping[int, str] | None = None,
    symmetries: Mapping[int, torch.Tensor] | None = None,
    oracle_symmetries: Mapping[int, torch.Tensor | tuple] | None = None,
    batch_size: int = 16,
    progress: bool = True,
) -> list[EvalCase]:
    """Turn crop-dataset items into evaluation cases, with a model's or the oracle's heatmaps.

    Args:
        dataset: an iterable of crop items (``kipode.data.crops.CropDataset`` or dicts with
            ``"image"``, ``"K"``, ``"R"``, ``"t"``, ``"t_est"``, ``"obj_id"``, ``"keypoints_2d"``).
        keypoints: obj_id -> ``(N, 3)`` object-frame keypoints (the model's own for a model).
        model: a ``KeypointUNet``; ``None`` uses :func:`oracle_log_heatmaps` around the
            true projected keypoints.
        images_per_object: keep at most this many items per object (the first ones).
        oracle_sigma: width in pixels of the oracle's Gaussians.
        names: obj_id -> name (the procedural objects' names by default, ``obj_<id>`` else).
        symmetries: obj_id -> ``(S, 3, 3)`` (the procedural objects' own by default).
        oracle_symmetries: with ``model=None``, obj_id -> the symmetries ``(S, 3, 3)`` to mix
            the oracle's Gaussians over (:func:`symmetric_oracle_log_heatmaps`: a perfect network
            that cannot tell the symmetric poses apart), or a pair ``(symmetries, centre)`` when
            the axes miss the object's origin; objects not listed get one Gaussian per keypoint.
        batch_size: crops per forward pass of the model.
        progress: show a tqdm bar.

    Returns:
        A list of :class:`EvalCase`, in the dataset's order.
    """
    if images_per_object is not None and (not isinstance(images_per_object, int) or images_per_object < 1):
        raise ValueError(f"images_per_object: must be a positive int, got {images_per_object!r}")
    names = dict(_object_names() if names is None else names)
    symmetries = dict(_object_symmetries(names) if symmetries is None else symmetries)
    if oracle_symmetries is not None and model is not None:
        raise ValueError("oracle_symmetries: only for the oracle (model=None); "
                         "a model draws its own heatmaps")
    mixtures = {int(oid): (v if isinstance(v, tuple) else (v, None))
                for oid, v in (oracle_symmetries or {}).items()}
    counts: dict[int, int] = {}
    pending: list[dict] = []
    cases: list[EvalCase] = []

    def flush():
        if not pending:
            return
        if model is None:
            heat = [oracle_log_heatmaps(p["keypoints_2d"], p["image"].shape[-1], oracle_sigma)
                    if p["obj_id"] not in mixtures else
                    symmetric_oracle_log_heatmaps(p["keypoints"], p["R"], p["t"], p["K"],
                                                  mixtures[p["obj_id"]][0], p["image"].shape[-1],
                                                  oracle_sigma, centre=mixtures[p["obj_id"]][1])
                    for p in pending]
        else:
            from kipode.model import predict_log_heatmaps

            images = torch.stack([p["image"] for p in pending])
            ids = torch.tensor([p["obj_id"] for p in pending])
            heat = list(predict_log_heatmaps(model, images, ids, batch_size=batch_size).cpu())
        for p, h in zip(pending, heat):
            oid = p["obj_id"]
            cases.append(EvalCase(
                name=names.get(oid, f"obj_{oid:06d}"), log_heatmaps=h.to(torch.float32),
                keypoints=p["keypoints"], K=p["K"], t_est=p["t_est"], R=p["R"], t=p["t"],
                symmetries=symmetries.get(oid)))
        pending.clear()

    source: Iterable = dataset
    total = len(dataset) if hasattr(dataset, "__len__") else None
    records = getattr(dataset, "records", None)
    if images_per_object is not None and records is not None and hasattr(dataset, "__getitem__"):
        # A crop dataset over BOP records: pick the items from the records' obj_ids first, so
        # that only the crops kept are cut.
        seen: dict[int, int] = {}
        picked = []
        for i, rec in enumerate(records):
            oid = int(rec.obj_id)
            if seen.get(oid, 0) < images_per_object:
                seen[oid] = seen.get(oid, 0) + 1
                picked.append(i)
        source, total = (dataset[i] for i in picked), len(picked)
    bar = tqdm(source, desc="heatmaps" if model is not None else "oracle heatmaps", total=total,
               disable=not progress, unit="img", file=sys.stderr)
    for item in bar:
        oid = int(_item_value(item, "obj_id"))
        if images_per_object is not None and counts.get(oid, 0) >= images_per_object:
            continue
        if oid not in keypoints:
            raise ValueError(f"keypoints: no keypoints for obj_id {oid}; have {sorted(keypoints)}")
        counts[oid] = counts.get(oid, 0) + 1
        pending.append({
            "obj_id": oid,
            "image": as_tensor(_item_value(item, "image"), "image").to(torch.float32),
            "keypoints_2d": as_tensor(_item_value(item, "keypoints_2d"), "keypoints_2d").to(torch.float64),
            "keypoints": as_tensor(keypoints[oid], "keypoints").to(torch.float64),
            "K": as_tensor(_item_value(item, "K"), "K").to(torch.float64),
            "t_est": as_tensor(_item_value(item, "t_est"), "t_est").to(torch.float64),
            "R": as_tensor(_item_value(item, "R"), "R").to(torch.float64),
            "t": as_tensor(_item_value(item, "t"), "t").to(torch.float64),
        })
        if len(pending) >= batch_size:
            flush()
    flush()
    if not cases:
        raise ValueError("dataset: no items to evaluate")
    order = {name: oid for oid, name in sorted(names.items(), reverse=True)}
    return sorted(cases, key=lambda c: order.get(c.name, 1 << 30))  # by obj_id, stable within one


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
            procedural objects' furthest-point keypoints.
        oracle_sigma: width of the oracle's Gaussians, pixels (``model=None`` only).
        translation_steps: translation grid points per image axis (the paper: 11).
        progress: show tqdm bars.

    Returns:
        An :class:`EvaluationResult`.
    """
    if keypoints is None:
        keypoints = _keypoints_from_meta(meta) if meta is not None else default_keypoints()
    cases = make_cases(dataset, keypoints, model=model, images_per_object=images_per_object,
                       oracle_sigma=oracle_sigma, names=_names_from_meta(meta), progress=progress)
    return evaluate_cases(cases, recursion=recursion, approx=approx, levels=levels, seed=seed,
                          translation_steps=translation_steps, progress=progress)


def default_keypoints(n: int = 16, seed: int = 0) -> dict[int, torch.Tensor]:
    """obj_id -> the procedural objects' furthest-point keypoints ``(n, 3)``."""
    from kipode.keypoints import farthest_point_sampling
    from kipode.objects import OBJECT_NAMES, make_object

    return {i + 1: farthest_point_sampling(make_object(name).mesh, n=n, seed=seed)
            for i, name in enumerate(OBJECT_NAMES)}


def _keypoints_from_meta(meta: Mapping) -> dict[int, torch.Tensor]:
    kp = meta.get("keypoints") if isinstance(meta, Mapping) else None
    if not kp:
        raise ValueError("meta: has no 'keypoints' (obj_id -> (N, 3)); is it a kipode checkpoint's metadata?")
    return {int(k): torch.as_tensor(v, dtype=torch.float64) for k, v in kp.items()}


def _names_from_meta(meta: Mapping | None) -> dict[int, str] | None:
    names = _object_names()
    objs = meta.get("objects") if isinstance(meta, Mapping) else None
    if isinstance(objs, Mapping):  # {obj_id: name}
        names.update({int(k): str(v) for k, v in objs.items()})
    elif isinstance(objs, Sequence):  # a checkpoint's [{"name", "obj_id"}, ...]
        names.update({int(o["obj_id"]): str(o["name"]) for o in objs if isinstance(o, Mapping)})
    return names


def _cache_root() -> Path:
    env = os.environ.get("KIPODE_CACHE")
    if env:
        return Path(env)
    repo = Path(__file__).resolve().parents[1]
    if (repo / "pyproject.toml").exists() and os.access(repo, os.W_OK):
        return repo / "build" / "cache"
    return Path(tempfile.gettempdir()) / "kipode-cache"


#: Added to the user's seed for synthetic *test* images, so that ``--seed 1`` never renders the
#: images of a training set written with seed 1 (the synthetic writer draws image ``g`` from
#: ``(seed, g)`` whatever the split).
TEST_SEED_OFFSET = 7_000_000


def synthetic_test_set(seed: int, images_per_object: int, *, objects: Sequence[str] | None = None,
                       cache_dir: str | os.PathLike | None = None, progress: bool = True) -> Path:
    """A fresh synthetic BOP test set made from ``seed``, written once and reused.

    Images hold one to three objects; images are added (the writer resumes) until every
    object has ``images_per_object`` instances that pass the paper's filter (at most 95 %
    occluded). The images are drawn from ``seed + TEST_SEED_OFFSET``, never from a training
    seed. The set lives under ``cache_dir`` (default ``$KIPODE_CACHE``, else ``build/cache``
    in the repository, else the temp dir) in a folder named by the seed, the size and the
    objects; it is written to a temporary folder and renamed when complete, so an
    interrupted run never leaves a set that looks complete.

    Args:
        seed: the test set's seed.
        images_per_object: instances wanted per object.
        objects: object names (default: all of :data:`kipode.objects.OBJECT_NAMES`).
        cache_dir: where the set goes.
        progress: show the writer's progress bar.

    Returns:
        The dataset's root folder (``BopDataset(root, split="test")`` reads it).
    """
    from kipode.objects import OBJECT_NAMES

    objects = list(OBJECT_NAMES if objects is None else objects)
    unknown = [o for o in objects if o not in OBJECT_NAMES]
    if unknown or not objects:
        raise ValueError(f"objects: unknown {unknown}; available names: {OBJECT_NAMES}")
    if isinstance(images_per_object, bool) or not isinstance(images_per_object, int) or images_per_object < 1:
        raise ValueError(f"images_per_object: must be a positive int, got {images_per_object!r}")
    base = Path(cache_dir) if cache_dir is not None else _cache_root()
    root = base / f"synthetic-test-seed{int(seed)}-n{images_per_object}-{'-'.join(objects)}"
    if (root / ".complete").exists():
        return root
    base.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=root.name + ".", dir=base))
    try:
        _write_synthetic(tmp, objects, images_per_object, int(seed) + TEST_SEED_OFFSET, progress)
        (tmp / ".complete").write_text("ok\n")
        if root.exists():
            shutil.rmtree(root)
        tmp.rename(root)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return root


def _write_synthetic(root: Path, objects: Sequence[str], images_per_object: int, seed: int,
                     progress: bool) -> None:
    """Write test images until each object has ``images_per_object`` kept instances."""
    from kipode.data.bop import BopDataset
    from kipode.data.synthetic import default_render_workers, write_dataset
    from kipode.objects import make_object

    models = [make_object(n) for n in objects]
    # One to three objects per image: about two in five images show a given object of five.
    n_images = math.ceil(1.3 * images_per_object * len(models) / 2.0) + 2
    for _ in range(12):
        write_dataset(root, models, split="test", n_images=n_images, seed=seed, progress=progress,
                      workers=default_render_workers())
        counts: dict[int, int] = {}
        for rec in BopDataset(root, split="test"):
            counts[rec.obj_id] = counts.get(rec.obj_id, 0) + 1
        short = [m.obj_id for m in models if counts.get(m.obj_id, 0) < images_per_object]
        if not short:
            return
        n_images = math.ceil(n_images * 1.4) + 2
    raise RuntimeError(f"synthetic test set: objects {short} still have fewer than {images_per_object} "
                       f"usable instances after {n_images} images")


# ----------------------------------------------------------------------------- command line


def add_cli_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``evaluate`` subcommand's options to ``parser``."""
    parser.add_argument("--checkpoint", default=None,
                        help="model checkpoint (default: the shipped model, data/models/default.pt)")
    parser.add_argument("--oracle", type=float, default=None, metavar="SIGMA_PX",
                        help="use Gaussian heatmaps of this width (pixels) around the true keypoints "
                             "instead of a model: an ideal-network reference and a smoke test")
    parser.add_argument("--oracle-symmetric", action="store_true",
                        help="with --oracle: mix each keypoint's Gaussian over the object's symmetries "
                             "(the clamp's half turn, the bowl's turns about its axis): a perfect network "
                             "that cannot tell the symmetric poses apart")
    parser.add_argument("--dataset", default="synthetic",
                        help="'synthetic' (a fresh test set made from --seed, cached under build/cache) "
                             "or the root of a BOP dataset (default: %(default)s)")
    parser.add_argument("--split", default="test", help="BOP split to read (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the test set, the crops and the position noise (default: %(default)s)")
    parser.add_argument("--images-per-object", type=int, default=20,
                        help="test images per object (default: %(default)s)")
    parser.add_argument("--recursion", type=int, default=3,
                        help="HEALPix recursion of the rotation grid, coarse-to-fine above 3 "
                             "(default: %(default)s)")
    parser.add_argument("--approx", default="coupled",
                        help="'coupled' (Eq. 6), 'independent' (Eq. 4) or a number tau "
                             "(default: %(default)s)")
    parser.add_argument("--translation-steps", type=int, default=11,
                        help="translation grid points per image axis over 10 mm (default: %(default)s, "
                             "the paper's 11 x 11)")
    parser.add_argument("--json", default=None, metavar="OUT", help="write the results as JSON here")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    return parser


def _crop_dataset(records, keypoints, crop_size: int, seed: int):
    from kipode.data.crops import CropDataset

    return CropDataset(records, keypoints, crop_size=crop_size, augment=False, seed=seed,
                       position_noise=0.010)


def run_cli(args: argparse.Namespace) -> int:
    """Run ``python -m kipode evaluate`` from parsed arguments; returns the exit status."""
    from kipode.data.bop import BopDataset

    progress = not args.no_progress
    approx = parse_approx(args.approx)
    _check_recursion(args.recursion)
    if args.images_per_object < 1:
        raise ValueError(f"--images-per-object: must be positive, got {args.images_per_object}")
    if args.oracle is not None and args.checkpoint is not None:
        raise ValueError("--oracle, --checkpoint: give one of them (the oracle needs no model)")
    if args.oracle_symmetric and args.oracle is None:
        raise ValueError("--oracle-symmetric: needs --oracle SIGMA_PX (it shapes the oracle's heatmaps)")
    if args.oracle is not None and not args.oracle > 0:
        raise ValueError(f"--oracle: the Gaussians' width must be a positive number of pixels, "
                         f"got {args.oracle}")
    t0 = time.perf_counter()
    if args.oracle is not None:
        model, meta = None, None
        keypoints = default_keypoints()
        crop_size = 64
        source = f"{'symmetric ' if args.oracle_symmetric else ''}oracle heatmaps (sigma {args.oracle:g} px)"
    else:
        from kipode.checkpoint import load_model

        model, meta = load_model(args.checkpoint)
        keypoints = _keypoints_from_meta(meta)
        crop_size = int(meta.get("crop_size", 64))
        source = f"model {args.checkpoint or 'shipped default'}"
    if args.dataset == "synthetic":
        root = synthetic_test_set(args.seed, args.images_per_object, progress=progress)
    else:
        root = Path(args.dataset)
        if not root.is_dir():
            raise FileNotFoundError(f"--dataset: {root} is not a folder (give 'synthetic' or a BOP root)")
    records = [r for r in BopDataset(root, split=args.split) if int(r.obj_id) in keypoints]
    if not records:
        raise ValueError(f"--dataset: {root} ({args.split}) has no usable records of the objects "
                         f"{sorted(keypoints)}")
    t_data = time.perf_counter() - t0
    # Crop i is drawn from (seed, i) over the whole split, so an image's crop does not depend on
    # how many images are asked for; make_cases cuts only the first crops of each object.
    crops = _crop_dataset(records, keypoints, crop_size, args.seed)
    t1 = time.perf_counter()
    cases = make_cases(crops, keypoints, model=model, images_per_object=args.images_per_object,
                       oracle_sigma=args.oracle if args.oracle is not None else 1.0,
                       oracle_symmetries=_oracle_mixtures() if args.oracle_symmetric else None,
                       names=_names_from_meta(meta), progress=progress)
    t_heat = time.perf_counter() - t1
    result = evaluate_cases(cases, recursion=args.recursion, approx=approx, seed=args.seed,
                            translation_steps=args.translation_steps, progress=progress)
    print(f"kipode evaluate: {source} on {root} ({args.split}), seed {args.seed}")
    print(result.table())
    print(f"time: data {t_data:.1f} s, crops + heatmaps {t_heat:.1f} s, distributions {result.seconds:.1f} s "
          f"({1000 * result.seconds / len(cases):.0f} ms per image)")
    if args.json:
        out = Path(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result.to_json(), indent=2) + "\n")
        print(f"wrote {out}")
    return 0
