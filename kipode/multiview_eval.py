"""Multi-view evaluation: the same object instances scored with 1, 2, ..., K views fused.

The scheme. A :class:`ViewGroup` is one object instance of a static scene seen in ``V`` images
(:func:`kipode.data.multiview_data.group_records`): one :class:`kipode.evaluate.EvalCase` per view,
each a crop cut by the paper's protocol (:class:`kipode.data.crops.CropDataset`, crop ``i`` of the
split drawn from ``(seed, i)`` exactly as the single-view protocol draws it) with a model's or the
oracle's heatmaps (:func:`kipode.cases.make_cases`), and each view's camera in the scene's world
(:func:`kipode.data.multiview_data.scene_cameras`: ``scene_camera.json``'s ``cam_R_w2c`` /
``cam_t_w2c``, or LM-O's cameras from its objects' ground truth).

The fused frame is the *first* view's camera: camera ``k`` is passed on as ``cam_k_T_cam_1 =
cam_k_T_world @ inv(cam_1_T_world)`` (the first exactly the identity and zero), the rotation grid
is over ``cam_1_R_obj`` and the truth read is the first view's annotation. The translation grid is
the first camera's image-plane grid (:func:`kipode.multiview.world_translation_grid`) around the
mean of the ``k`` views' position estimates mapped into that frame (``true_position``: the truth).
So one view is the single-view protocol on the same crop, to the last bit
(:func:`kipode.multiview.fused_rotation_distribution` runs the single-view kernel), and ``k`` views
are :func:`kipode.multiview.fused_rotation_distribution` of the group's first ``k`` views, each
with the same approximation. Above :data:`kipode.evaluate.DENSE_MAX_RECURSION` the coarse-to-fine
path (:func:`kipode.multiview.refined_fused_rotation_distribution`) serves, as for one view.

:func:`evaluate_views` scores every group at each ``k = 1 .. K`` with
:meth:`kipode.metrics.ObjectResult.score` (meanLL at the true cell, spread, randomised credible
mass, tie-breaking draws from a generator seeded with ``seed`` anew for each ``k``), giving one
:class:`kipode.metrics.EvaluationResult` per ``k`` with its bootstrap intervals, and the paired
meanLL differences between consecutive ``k`` on the same groups (:class:`ViewsEvaluation`).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import torch
from tqdm.auto import tqdm

from kipode.approximations import Approximation, Tau, parse_approximation
from kipode.calibration import TauFit, tau_grid
from kipode.cases import make_cases
from kipode.data.crops import CropDataset
from kipode.data.multiview_data import group_records, scene_cameras
from kipode.evaluate import DENSE_MAX_RECURSION
from kipode.likelihood import COUPLED
from kipode.metrics import (
    DEFAULT_LEVELS,
    EvalCase,
    EvaluationResult,
    ObjectResult,
    check_levels,
    paired_mean_ll,
)
from kipode.multiview import (
    View,
    fused_position,
    fused_rotation_distribution,
    refined_fused_rotation_distribution,
)
from kipode.so3 import check_recursion

__all__ = ["ViewGroup", "make_view_groups", "fused_distribution_for", "ViewsEvaluation", "evaluate_views",
           "fit_fused_tau"]


def _positive_int(value, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name}: must be a positive int, got {value!r}")
    return int(value)


@dataclass(eq=False)
class ViewGroup:
    """One object instance of a static scene seen in ``V`` views.

    Attributes:
        name: the object's name.
        obj_id: its BOP id.
        scene_id: the scene.
        im_ids: ``(V,)`` the images, in view order.
        cases: ``V`` :class:`kipode.evaluate.EvalCase`, one per view (crop, heatmaps, crop ``K``,
            position estimate, the truth in that view's camera).
        cam_R_world: ``(V, 3, 3)`` float64 the views' cameras in the scene's world,
            ``x_cam = cam_R_world @ x_world + cam_t_world``.
        cam_t_world: ``(V, 3)`` float64, metres.
    """

    name: str
    obj_id: int
    scene_id: int
    im_ids: tuple[int, ...]
    cases: tuple[EvalCase, ...]
    cam_R_world: torch.Tensor
    cam_t_world: torch.Tensor

    def __post_init__(self):
        n = len(self.cases)
        if n < 1 or len(self.im_ids) != n:
            raise ValueError(f"cases, im_ids: need one case per image and at least one, got {n} and "
                             f"{len(self.im_ids)}")
        self.cam_R_world = torch.as_tensor(self.cam_R_world, dtype=torch.float64)
        self.cam_t_world = torch.as_tensor(self.cam_t_world, dtype=torch.float64)
        if self.cam_R_world.shape != (n, 3, 3) or self.cam_t_world.shape != (n, 3):
            raise ValueError(f"cam_R_world, cam_t_world: expected ({n}, 3, 3) and ({n}, 3), got "
                             f"{tuple(self.cam_R_world.shape)} and {tuple(self.cam_t_world.shape)}")

    @property
    def n_views(self) -> int:
        """``V``."""
        return len(self.cases)

    @property
    def R(self) -> torch.Tensor:
        """``(3, 3)`` the true rotation in the fused frame: the first view's ``cam_R_obj``."""
        return self.cases[0].R

    @property
    def symmetries(self) -> torch.Tensor | None:
        """``(S, 3, 3)`` the object's symmetries, or ``None``."""
        return self.cases[0].symmetries

    def _check_k(self, k: int | None) -> int:
        k = self.n_views if k is None else _positive_int(k, "k")
        if k > self.n_views:
            raise ValueError(f"k: the group has {self.n_views} views, got k = {k}")
        return k

    def relative_cameras(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``cam_k_T_cam_1 = cam_k_T_world @ inv(cam_1_T_world)`` for every view: ``(V, 3, 3)``, ``(V, 3)``
        float64; the first exactly the identity and zero (the fused frame is the first camera)."""
        R1, t1 = self.cam_R_world[0], self.cam_t_world[0]
        R = self.cam_R_world @ R1.T  # (V, 3, 3)
        t = self.cam_t_world - (R @ t1[:, None])[..., 0]  # (V, 3)
        R[0], t[0] = torch.eye(3, dtype=torch.float64), 0.0
        return R, t

    def views(self, k: int | None = None) -> list[View]:
        """The first ``k`` views (default all) as :class:`kipode.multiview.View`, cameras in the first
        camera's frame, each with its case's :class:`kipode.approximations.CropContext`."""
        k = self._check_k(k)
        R, t = self.relative_cameras()
        return [View(c.log_heatmaps, c.K, R[j], t[j], context=c.context())
                for j, c in enumerate(self.cases[:k])]

    def prior_position(self, k: int | None = None, *, true_position: bool = False) -> torch.Tensor:
        """``(3,)`` metres, in the first camera's frame: the mean of the first ``k`` views' position
        estimates mapped there, ``cam_1_R_cam_j^T (t_est_j - cam_j_t_cam_1)`` (one view: its estimate,
        exactly); ``true_position``: the first view's true ``cam_t_obj``."""
        k = self._check_k(k)
        if true_position:
            return self.cases[0].t
        if k == 1:
            return self.cases[0].t_est
        R, t = self.relative_cameras()
        pts = [R[j].T @ (self.cases[j].t_est.to(torch.float64) - t[j]) for j in range(k)]
        return torch.stack(pts).mean(0).to(self.cases[0].t_est.dtype)


def make_view_groups(dataset, keypoints: Mapping[int, torch.Tensor], *, views: int, cameras="dataset",
                     model=None, oracle_sigma: float = 1.0, oracle_symmetries: Mapping | None = None,
                     names: Mapping[int, str] | None = None,
                     symmetries: Mapping[int, torch.Tensor] | None = None,
                     crop_size: int = 64, seed: int = 0, groups_per_object: int | None = None,
                     position_noise: float = 0.010, batch_size: int = 16,
                     progress: bool = True) -> list[ViewGroup]:
    """The instances of a BOP dataset seen in at least ``views`` images, as :class:`ViewGroup` of ``views``.

    Every record of the split gets the single-view protocol's crop (``CropDataset(records, keypoints,
    crop_size=crop_size, seed=seed, position_noise=position_noise)``: crop ``i`` from ``(seed, 0, i)``),
    so a view's crop is the one ``python -m kipode evaluate`` cuts for that record. Groups are
    :func:`kipode.data.multiview_data.group_records` of the images with a camera; each keeps its first
    ``views`` images (by image id), at most ``groups_per_object`` groups per object (the first ones).

    Args:
        dataset: a :class:`kipode.data.bop.BopDataset`.
        keypoints: obj_id -> ``(N, 3)`` object-frame keypoints (the model's own for a model).
        views: images per group, ``>= 1``.
        cameras: ``"dataset"`` or ``"objects"`` (:func:`kipode.data.multiview_data.scene_cameras`), or
            a mapping ``(scene_id, im_id) -> (cam_R_world, cam_t_world)``.
        model: a ``KeypointUNet``; ``None``: the oracle's Gaussian heatmaps (:func:`kipode.cases.make_cases`).
        oracle_sigma, oracle_symmetries, names, symmetries, batch_size: as for
            :func:`kipode.cases.make_cases`.
        crop_size: the crops' side, pixels.
        seed: the crops' and position estimates' seed.
        groups_per_object: at most this many groups per object (``None``: all).
        position_noise: the position estimate's noise, metres (the protocol: 10 mm).
        progress: show a progress bar.

    Returns:
        The groups, ordered by ``obj_id`` (as :func:`kipode.cases.make_cases` orders its cases), then
        by scene.

    Raises:
        ValueError: naming the argument; no instance seen in ``views`` images (naming the dataset).
    """
    views = _positive_int(views, "views")
    if groups_per_object is not None:
        groups_per_object = _positive_int(groups_per_object, "groups_per_object")
    records = list(dataset.records) if hasattr(dataset, "records") else list(dataset)
    cams = scene_cameras(dataset, cameras) if isinstance(cameras, str) else dict(cameras)
    chosen: dict[int, list[list[int]]] = {}
    for g in group_records(records, views, cameras=cams):
        oid = int(records[g[0]].obj_id)
        if groups_per_object is None or len(chosen.get(oid, [])) < groups_per_object:
            chosen.setdefault(oid, []).append(g[:views])
    if not chosen:
        where = getattr(dataset, "root", "dataset")
        raise ValueError(f"{where}: no object instance is seen (at most 95 % occluded) in {views} images "
                         "with a camera pose; lower --views or use a multi-view set")
    crops = CropDataset(records, dict(keypoints), crop_size=crop_size, augment=False, seed=seed,
                        position_noise=position_noise)
    out = []
    bar = tqdm(sorted(chosen), desc="multi-view heatmaps", disable=not progress, unit="object",
               file=sys.stderr)
    for oid in bar:
        idx = [i for g in chosen[oid] for i in g]
        cases = make_cases([crops[i] for i in idx], keypoints, model=model, oracle_sigma=oracle_sigma,
                           oracle_symmetries=oracle_symmetries, names=names, symmetries=symmetries,
                           batch_size=batch_size, progress=False)  # one object: the order is kept
        for n, g in enumerate(chosen[oid]):
            recs = [records[i] for i in g]
            R = torch.stack([torch.as_tensor(cams[(int(r.scene_id), int(r.im_id))][0]) for r in recs])
            t = torch.stack([torch.as_tensor(cams[(int(r.scene_id), int(r.im_id))][1]) for r in recs])
            out.append(ViewGroup(cases[n * views].name, oid, int(recs[0].scene_id),
                                 tuple(int(r.im_id) for r in recs), tuple(cases[n * views:(n + 1) * views]),
                                 R, t))
    return out


def fused_distribution_for(group: ViewGroup, k: int, recursion: int, approx: Approximation = COUPLED, *,
                           dense_max: int = DENSE_MAX_RECURSION, coarse_recursion: int | None = None,
                           true_position: bool = False, translation_steps: int = 11, depth_steps: int = 1,
                           relocate: bool = False):
    """The fused rotation distribution of a group's first ``k`` views, over ``cam_1_R_obj``.

    Dense up to ``dense_max`` (:func:`kipode.multiview.fused_rotation_distribution`), coarse-to-fine
    above (:func:`kipode.multiview.refined_fused_rotation_distribution`, from ``coarse_recursion``,
    default ``min(dense_max, recursion - 1)``), as :func:`kipode.evaluate.rotation_distribution_for`
    does for one view; with ``k = 1`` it equals that function's distribution of ``group.cases[0]``.

    Args:
        group: a :class:`ViewGroup`.
        k: the views fused, ``1 <= k <= group.n_views``.
        recursion: HEALPix level.
        approx: every view's approximation (an :class:`kipode.approximations.Approximation` or a spelling).
        dense_max, coarse_recursion: the dense limit and the coarse level above it.
        true_position: centre the translation grid on the true position.
        translation_steps: translation grid points per image axis over 10 mm.
        depth_steps: translation grid points along the first camera's axis over 10 mm, for ``k >= 2``
            views (one view is the single-view protocol's grid, whatever ``depth_steps``:
            :func:`kipode.multiview.world_translation_grid`).
        relocate: for ``k >= 2`` views, centre the grid on the views' own estimate of the position
            (:func:`kipode.multiview.fused_position`: a coarse pass over a 10 mm box, depth included)
            instead of the mean of their position estimates; not with ``true_position``. Measured on
            seed 41 (the oracle, 15 groups, recursion 4 from 2, 11 x 11 steps) it lifts 3 views'
            meanLL as a 5-step depth grid does, at a fifth of the cost; on a coarse grid (recursion
            2, 3 x 3 steps, 160 x 120 renders) it was measured to cost meanLL, hence off by default.

    Returns:
        A ``RotationDistribution``.
    """
    recursion = check_recursion(recursion)
    approx = parse_approximation(approx)
    views = group.views(k)
    kp = group.cases[0].keypoints
    t0 = group.prior_position(k, true_position=true_position)
    if relocate and k > 1 and not true_position:
        # Each view sees the others' depth error as a sideways shift: together they locate the object
        # better than the mean of their estimates, and the fine grid is centred there.
        t0 = fused_position(views, kp, t0, translation_steps=translation_steps, approx=approx)
    # One view keeps the single-view protocol's grid: it barely sees its own depth error, and k = 1 is
    # then the single-view number for the same crop.
    depth = 1 if k == 1 else depth_steps
    if recursion <= dense_max:
        return fused_rotation_distribution(views, kp, t0, recursion=recursion, depth_steps=depth,
                                           translation_steps=translation_steps, approx=approx)
    coarse = min(dense_max if coarse_recursion is None else coarse_recursion, recursion - 1)
    return refined_fused_rotation_distribution(views, kp, t0, recursion=recursion, coarse_recursion=coarse,
                                               translation_steps=translation_steps, depth_steps=depth,
                                               approx=approx)


def _approximations_by_views(approx, views: int) -> dict[int, Approximation]:
    """``k -> approximation`` for ``k = 1 .. views``: one for every ``k``, or a mapping with every ``k``."""
    if not isinstance(approx, Mapping):
        one = parse_approximation(approx)
        return {k: one for k in range(1, views + 1)}
    missing = [k for k in range(1, views + 1) if k not in approx]
    if missing:
        raise ValueError(f"approx: a mapping from the number of views needs every k = 1 .. {views}; "
                         f"missing {missing}")
    return {k: parse_approximation(approx[k]) for k in range(1, views + 1)}


@dataclass
class ViewsEvaluation:
    """The same groups scored with ``1 .. K`` views fused.

    Attributes:
        results: ``k -> EvaluationResult`` for ``k = 1 .. K``, every one over the same groups.
        groups: the number of groups (object instances).
        seconds: wall-clock time of the distributions.
    """

    results: dict[int, EvaluationResult] = field(default_factory=dict)
    groups: int = 0
    seconds: float = 0.0

    @property
    def views(self) -> int:
        """``K``, the most views fused."""
        return max(self.results)

    def mean_ll_by_views(self) -> dict[int, float]:
        """``k -> meanLL`` (the mean over objects)."""
        return {k: r.mean_ll for k, r in self.results.items()}

    def paired(self) -> dict:
        """Paired meanLL differences on the same groups: ``{"k+1 - k": {"mean", "ci"}}`` for consecutive
        ``k``, and ``"K - 1"`` when ``K > 2`` (:func:`kipode.metrics.paired_mean_ll`)."""
        ks = sorted(self.results)
        pairs = [(b, a) for a, b in zip(ks, ks[1:])] + ([(ks[-1], ks[0])] if len(ks) > 2 else [])
        out = {}
        for b, a in pairs:
            out.update(paired_mean_ll({str(b): self.results[b], str(a): self.results[a]}))
        return out

    def to_json(self, *, crops: bool = False) -> dict:
        """``{"views": K, "groups": n, "by_views": {"1": result JSON, ...}, "paired_views": {...}}``, each
        result's JSON as :meth:`kipode.metrics.EvaluationResult.to_json` writes it."""
        return {"views": int(self.views), "groups": int(self.groups),
                "by_views": {str(k): r.to_json(crops=crops) for k, r in sorted(self.results.items())},
                "paired_views": self.paired()}

    def table(self) -> str:
        """meanLL (with its 95 % interval), coverage and spread against the number of views."""
        first = self.results[min(self.results)]
        cov_head = "".join(f"  cov{a:<5g}" for a in first.levels)
        lines = [f"{self.groups} object instances, each scored with 1 .. {self.views} views fused",
                 f"{'views':<6}{'meanLL':>9}   {'95 % interval':<16}{'spread_deg':>11}{cov_head}"]
        for k, r in sorted(self.results.items()):
            iv = r.mean_ll_interval()
            spread = sum(o.spread_deg for o in r.objects.values()) / len(r.objects)
            cov = "".join(f"  {c:8.2f}" for c in r.coverage().values())
            lines.append(f"{k:<6}{r.mean_ll:9.3f}   [{iv.lo:6.2f}, {iv.hi:6.2f}]{spread:11.1f}{cov}")
        for name, d in self.paired().items():
            lo, hi = d["ci"]
            lines.append(f"paired {name}: {d['mean']:+.3f} [{lo:+.3f}, {hi:+.3f}]")
        return "\n".join(lines)


def evaluate_views(groups: Sequence[ViewGroup], views: int | None = None, *, recursion: int = 3,
                   approx: Approximation | Mapping[int, Approximation] = COUPLED,
                   levels: Sequence[float] = DEFAULT_LEVELS, seed: int = 0,
                   dense_max: int = DENSE_MAX_RECURSION, true_position: bool = False,
                   translation_steps: int = 11, depth_steps: int = 1, coarse_recursion: int | None = None,
                   relocate: bool = False, progress: bool = True) -> ViewsEvaluation:
    """Score every group with its first ``k = 1 .. views`` views fused: meanLL, coverage, spread.

    For each ``k`` the groups are scored in order by :meth:`kipode.metrics.ObjectResult.score`
    (the fused distribution's log density at the true cell, its spread around the truth, the
    truth's randomised credible mass with ties broken by a generator seeded with ``seed``), so
    ``k = 1`` is :func:`kipode.evaluate.evaluate_cases` on the groups' first cases, number for number.

    Args:
        groups: the groups (:func:`make_view_groups`).
        views: ``K``, the most views fused (default: the fewest views of any group).
        recursion: HEALPix level (coarse-to-fine above ``dense_max``).
        approx: every view's approximation, or a mapping ``k -> approximation`` with every ``k = 1 ..
            views`` (e.g. the fused tau of each number of views, :func:`fit_fused_tau`).
        levels: credible levels of the coverage.
        seed: seed of the tie-breaking draws.
        dense_max: highest level computed densely.
        true_position: centre the translation grid on the true position.
        translation_steps: translation grid points per image axis (the paper: 11).
        depth_steps: translation grid points along the first camera's axis for ``k >= 2`` views
            (:func:`fused_distribution_for`).
        coarse_recursion: the densely scored level above ``dense_max`` (:func:`fused_distribution_for`).
        relocate: centre the grid of ``k >= 2`` views on their own position estimate
            (:func:`fused_distribution_for`).
        progress: show a progress bar.

    Returns:
        A :class:`ViewsEvaluation`.

    Raises:
        ValueError: naming ``groups`` (empty, or a group with fewer than ``views`` views) or ``views``.
    """
    groups = list(groups)
    if not groups:
        raise ValueError("groups: empty, nothing to evaluate")
    for i, g in enumerate(groups):
        if not isinstance(g, ViewGroup):
            raise ValueError(f"groups[{i}]: expected a kipode.multiview_eval.ViewGroup, "
                             f"got {type(g).__name__}")
    fewest = min(g.n_views for g in groups)
    views = fewest if views is None else _positive_int(views, "views")
    if views > fewest:
        raise ValueError(f"views: {views} views asked, but a group has only {fewest}")
    recursion = check_recursion(recursion)
    by_k = _approximations_by_views(approx, views)
    levels = check_levels(levels)
    out = ViewsEvaluation(groups=len(groups))
    start = time.perf_counter()
    names = ", ".join(dict.fromkeys(a.name for a in by_k.values()))
    bar = tqdm(total=views * len(groups), desc=f"fused distributions (recursion {recursion}, {names})",
               disable=not progress, unit="dist", file=sys.stderr)
    for k in range(1, views + 1):
        result = EvaluationResult(recursion=recursion, approx=by_k[k], levels=levels)
        gen = torch.Generator().manual_seed(int(seed))
        for g in groups:
            dist = fused_distribution_for(g, k, recursion, by_k[k], dense_max=dense_max,
                                          coarse_recursion=coarse_recursion, true_position=true_position,
                                          translation_steps=translation_steps, depth_steps=depth_steps,
                                          relocate=relocate)
            result.objects.setdefault(g.name, ObjectResult(g.name)).score(dist, g.R, g.symmetries, gen)
            bar.update(1)
        out.results[k] = result
    bar.close()
    out.seconds = time.perf_counter() - start
    for r in out.results.values():
        r.seconds = out.seconds / views
    return out


def fit_fused_tau(groups: Sequence[ViewGroup], views: int | None = None, *, taus: Sequence[float],
                  recursion: int = 3, levels: Sequence[float] = DEFAULT_LEVELS, seed: int = 0,
                  **grid) -> dict[int, TauFit]:
    """The calibrated tau of fused distributions, fitted for each number of views on calibration groups.

    One view's tau (:func:`kipode.calibration.fit_tau`) assumes that each view's errors are its own;
    a network's errors on one object seen from several sides are not independent (the same blind
    spots, the same symmetric confusions), so a product of ``k`` views counts them ``k`` times and
    the tau that calibrates one view is too sharp for several. Here every grid tau scores the groups
    with :func:`evaluate_views` (``Tau(tau)`` in every view) and each ``k`` gets its own
    :class:`kipode.calibration.TauFit` by ``fit_tau``'s rule (the meanLL-optimal tau, the parabola's
    vertex in log tau, and the coverage-matching one). Use groups of a seed recorded as
    ``tau-selection`` (:mod:`kipode.seeds`), never the test groups.

    Args:
        groups: the calibration groups (:func:`make_view_groups`).
        views: ``K`` (default: the fewest views of any group).
        taus: the grid of taus, each > 0.
        recursion, levels, seed: as for :func:`evaluate_views`.
        **grid: the fused grid, passed on to :func:`evaluate_views` (``dense_max``, ``coarse_recursion``,
            ``translation_steps``, ``depth_steps``, ``true_position``).

    Returns:
        ``k -> TauFit`` for ``k = 1 .. K``.

    Raises:
        ValueError: naming ``taus`` (empty, or not positive numbers), or as :func:`evaluate_views`.
    """
    grid_taus = tau_grid(taus)
    grid.setdefault("progress", False)
    lv = check_levels(levels)
    scored = [evaluate_views(groups, views, recursion=recursion, approx=Tau(t), levels=lv, seed=seed, **grid)
              for t in grid_taus]
    n = scored[0].groups
    return {k: TauFit.from_scores(grid_taus, [ev.results[k].mean_ll for ev in scored],
                                  [ev.results[k].coverage() for ev in scored], n, lv)
            for k in sorted(scored[0].results)}
