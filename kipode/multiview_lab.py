"""Lesson 11's experiments on fused views: pairs of views of one instance, and the next best view trial.

The scheme. Both functions work on :class:`kipode.multiview_eval.ViewGroup` (one object instance
seen in ``V`` views, the fused frame the first view's camera) and leave the fusion itself to
:func:`kipode.multiview_eval.fused_distribution_for`.

:func:`view_pairs` cuts a long group (an LM-O object seen in a dozen images) into disjoint pairs
``(j, j + V // 2)``: half a sequence apart, so that the two cameras of a pair differ more than
neighbouring frames do, and every view is used once. Each pair is a group of its own, its first
view's camera its world.

:func:`next_view_trial` plays the next best view on one group. The belief is the fused distribution
of the first view alone; the candidates are the group's other cameras (their images are not read);
:func:`kipode.multiview.information_gains` predicts each candidate's gain from the belief (rotations
drawn from it, Gaussian heatmaps at their projections as uncertain as the first view's own,
:func:`entropy_width_px`, translation held at the first view's position estimate). Then every
candidate is *really* fused with the first view, from its own heatmaps, and scored at the truth.
So one trial gives the gains, the choice, and the log-likelihood of the truth after each possible
second view: the next best view's is the chosen one's, a uniformly random choice's expected value is
their mean, the best choice in hindsight their maximum.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch

from kipode.approximations import Approximation, parse_approximation
from kipode.evaluate import DENSE_MAX_RECURSION
from kipode.likelihood import COUPLED
from kipode.multiview import information_gains
from kipode.multiview_eval import ViewGroup, fused_distribution_for
from kipode.viewpoints import ViewpointWidths, viewing_directions

__all__ = ["heatmap_width_px", "keypoint_entropy_widths", "entropy_width_px", "fit_viewpoint_widths",
           "camera_angle_deg", "subgroup", "view_pairs",
           "NextViewTrial", "next_view_trial"]


def _check_group(group) -> ViewGroup:
    if not isinstance(group, ViewGroup):
        raise ValueError(f"group: expected a kipode.multiview_eval.ViewGroup, got {type(group).__name__}")
    return group


def heatmap_width_px(log_heatmaps) -> float:
    """A crop's heatmaps' typical width: the median over channels of ``sqrt((var_u + var_v) / 2)``, pixels.

    Each channel's variance is that of its own distribution over the crop's pixels, so a Gaussian of
    ``sigma`` pixels (well inside the crop) reads ``sigma``; a blurred or two-peaked channel reads
    wider, and the median keeps a few such channels from deciding. The next best view's heatmap
    model can take its width from the views already seen (a network's heatmaps are wider than its
    training targets).

    Args:
        log_heatmaps: ``(N, r, r)`` log-softmax heatmaps, ``[i, v, u]``.

    Returns:
        The width in pixels.

    Example:
        >>> from kipode.data.crops import gaussian_log_heatmaps
        >>> round(heatmap_width_px(gaussian_log_heatmaps(torch.tensor([[20.0, 30.0]]), 64, 2.0)), 3)
        2.0
    """
    h = torch.as_tensor(log_heatmaps)
    if h.dim() != 3 or h.shape[-1] != h.shape[-2]:
        raise ValueError(f"log_heatmaps: expected (N, r, r), got {tuple(h.shape)}")
    p = h.to(torch.float64).exp()  # (N, r, r)
    ar = torch.arange(h.shape[-1], dtype=torch.float64)
    pu, pv = p.sum(-2), p.sum(-1)  # (N, r): the marginals over u (columns) and v (rows)
    var = [(q * ar**2).sum(-1) - (q * ar).sum(-1) ** 2 for q in (pu, pv)]  # 2 x (N,)
    return float(((var[0] + var[1]) / 2).clamp(min=0).sqrt().median())


def keypoint_entropy_widths(log_heatmaps) -> torch.Tensor:
    """Each channel's entropy width: the Gaussian as uncertain as it, ``sqrt(exp(H) / (2 pi e))`` pixels.

    The per-keypoint widths of :func:`entropy_width_px` (which takes their median).

    Args:
        log_heatmaps: ``(*, N, r, r)`` log-softmax heatmaps ``[..., i, v, u]``.

    Returns:
        ``(*, N)`` float64 widths, pixels (no less than about 0.24: see :func:`entropy_width_px`).

    Example:
        >>> from kipode.data.crops import gaussian_log_heatmaps
        >>> uv = torch.tensor([[20.0, 30.0], [32.0, 32.0]])
        >>> h = gaussian_log_heatmaps(uv, 64, torch.tensor([1.0, 3.0]))
        >>> [round(w, 3) for w in keypoint_entropy_widths(h).tolist()]
        [1.0, 3.0]
    """
    h = torch.as_tensor(log_heatmaps)
    if h.dim() < 3 or h.shape[-1] != h.shape[-2] or not h.is_floating_point():
        raise ValueError(f"log_heatmaps: expected floating (*, N, r, r), got {tuple(h.shape)} {h.dtype}")
    logp = h.to(torch.float64).flatten(-2)  # (*, N, r r)
    # 0 log 0 = 0: a pixel of no mass adds nothing (exp(-inf) * -inf would be nan)
    H = -torch.where(torch.isfinite(logp), logp.exp() * logp, torch.zeros_like(logp)).sum(-1)  # (*, N)
    return (H.exp() / (2 * math.pi * math.e)).sqrt()


def entropy_width_px(log_heatmaps) -> float:
    """The width of the Gaussian as uncertain as the heatmaps, ``sqrt(exp(H) / (2 pi e))`` pixels (a median).

    ``H`` is each channel's entropy over the crop's pixels (nats; a pixel is one unit of area), and an
    isotropic 2-D Gaussian of ``sigma`` pixels has entropy ``ln(2 pi e sigma**2)``: the width returned
    is the median over channels of the Gaussian widths of equal entropy. Unlike a variance
    (:func:`heatmap_width_px`), an entropy is not inflated by a far second peak or a long tail: a
    heatmap split between two sharp peaks reads as a Gaussian of twice the area, not one spanning both
    peaks. So it is the next best view's model of how sure the network is: the candidate's heatmaps
    are predicted as sure as the views seen so far. Pixels make the entropy discrete: a heatmap
    sharper than about half a pixel reads no less than ``1 / sqrt(2 pi e)``, about 0.24 px.

    Args:
        log_heatmaps: ``(N, r, r)`` log-softmax heatmaps ``[i, v, u]``, or ``(V, N, r, r)``: several
            views' (the median over all their channels).

    Returns:
        The width in pixels.

    Example:
        >>> from kipode.data.crops import gaussian_log_heatmaps
        >>> round(entropy_width_px(gaussian_log_heatmaps(torch.tensor([[20.0, 30.0]]), 64, 2.0)), 3)
        2.0
    """
    h = torch.as_tensor(log_heatmaps)
    if h.dim() not in (3, 4) or h.shape[-1] != h.shape[-2] or not h.is_floating_point():
        raise ValueError(f"log_heatmaps: expected floating (N, r, r) or (V, N, r, r), got "
                         f"{tuple(h.shape)} {h.dtype}")
    return float(keypoint_entropy_widths(h).median())


def fit_viewpoint_widths(groups: Sequence[ViewGroup], kappa: float = 4.0) -> dict[str, ViewpointWidths]:
    """Each object's :class:`kipode.viewpoints.ViewpointWidths`: how wide a network's heatmaps are, by side.

    Every view of every group gives one sample: the direction it looked from (the truth's
    :func:`kipode.viewpoints.viewing_directions`) and each keypoint's entropy width
    (:func:`keypoint_entropy_widths`). Fit it on views of a seed kept for choices (never the test
    seed the next best view is scored on): it reads the true poses.

    Args:
        groups: :class:`kipode.multiview_eval.ViewGroup` made with the network whose heatmaps the next
            best view will predict.
        kappa: the kernel's concentration (:class:`kipode.viewpoints.ViewpointWidths`).

    Returns:
        ``{object name: ViewpointWidths}``.
    """
    if not isinstance(groups, Sequence) or not len(groups):
        raise ValueError("groups: expected a non-empty sequence of ViewGroup")
    samples: dict[str, tuple[list, list]] = {}
    for g in map(_check_group, groups):
        dirs, widths = samples.setdefault(g.name, ([], []))
        for case in g.cases:
            dirs.append(viewing_directions(case.R.to(torch.float64), case.t.to(torch.float64)))
            widths.append(keypoint_entropy_widths(case.log_heatmaps))
    return {name: ViewpointWidths(torch.stack(d), torch.stack(w), kappa) for name, (d, w) in samples.items()}


def camera_angle_deg(group: ViewGroup, a: int = 0, b: int = 1) -> float:
    """The angle between the viewing directions of views ``a`` and ``b`` of ``group``, degrees.

    The rotation ``cam_b_R_cam_a`` between the two cameras, as a geodesic angle (the roll about the
    optical axis included).
    """
    group = _check_group(group)
    for name, k in (("a", a), ("b", b)):
        if not isinstance(k, int) or not 0 <= k < group.n_views:
            raise ValueError(f"{name}: must be a view index in [0, {group.n_views}), got {k!r}")
    R = group.cam_R_world[b] @ group.cam_R_world[a].T  # (3, 3)
    c = (float(torch.trace(R)) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))  # clamped: rounding pushes |c| past 1


def subgroup(group: ViewGroup, indices: Sequence[int]) -> ViewGroup:
    """The views ``indices`` of ``group``, in that order, as a group of their own (the first its world).

    Raises:
        ValueError: an empty ``indices``, an index out of range or a repeated one.
    """
    group = _check_group(group)
    idx = [int(i) for i in indices]
    if not idx or len(set(idx)) != len(idx) or any(not 0 <= i < group.n_views for i in idx):
        raise ValueError(f"indices: need distinct view indices in [0, {group.n_views}), got {list(indices)}")
    sel = torch.tensor(idx)
    return ViewGroup(group.name, group.obj_id, group.scene_id, tuple(group.im_ids[i] for i in idx),
                     tuple(group.cases[i] for i in idx), group.cam_R_world[sel], group.cam_t_world[sel])


def view_pairs(groups: Sequence[ViewGroup], pairs_per_group: int | None = None) -> list[ViewGroup]:
    """Disjoint pairs of views ``(j, j + V // 2)``, ``j = 0 .. V // 2 - 1``, of each group, as 2-view groups.

    Args:
        groups: the groups (at least two views each).
        pairs_per_group: at most this many pairs of each group (the first ones; ``None``: all).

    Returns:
        The pairs, group by group, in order of ``j``.
    """
    if pairs_per_group is not None and (not isinstance(pairs_per_group, int) or pairs_per_group < 1):
        raise ValueError(f"pairs_per_group: must be a positive int or None, got {pairs_per_group!r}")
    out = []
    for i, g in enumerate(groups):
        g = _check_group(g)
        if g.n_views < 2:
            raise ValueError(f"groups[{i}]: has {g.n_views} view; a pair needs two")
        half = g.n_views // 2
        n = half if pairs_per_group is None else min(half, pairs_per_group)
        out.extend(subgroup(g, (j, j + half)) for j in range(n))
    return out


@dataclass(frozen=True)
class NextViewTrial:
    """One group's next best view trial.

    Attributes:
        name: the object's name.
        gains: ``(C,)`` float64 the predicted information gain of each candidate (views ``1 .. V - 1``), nats.
        chosen: the index (into the candidates) of the largest gain.
        log_likelihoods: ``(C,)`` float64 ``ln p(R_true)`` of the first view fused with each candidate.
        first: ``ln p(R_true)`` of the first view alone.
    """

    name: str
    gains: torch.Tensor
    chosen: int
    log_likelihoods: torch.Tensor
    first: float

    @property
    def next_best(self) -> float:
        """``ln p(R_true)`` after the chosen view."""
        return float(self.log_likelihoods[self.chosen])

    @property
    def random(self) -> float:
        """The expected ``ln p(R_true)`` after a uniformly random candidate: their mean."""
        return float(self.log_likelihoods.mean())

    @property
    def hindsight(self) -> float:
        """``ln p(R_true)`` after the best candidate in hindsight: their maximum."""
        return float(self.log_likelihoods.max())


def next_view_trial(group: ViewGroup, recursion: int = 2, approx: Approximation = COUPLED, *,
                    sigma_px: float | ViewpointWidths | Mapping[str, ViewpointWidths] | None = None,
                    samples: int = 32,
                    generator: torch.Generator | None = None, translation_steps: int = 11,
                    depth_steps: int = 1, dense_max: int = DENSE_MAX_RECURSION,
                    relocate: bool = False) -> NextViewTrial:
    """The next best view after ``group``'s first view, against every other choice (see the module).

    Args:
        group: a :class:`kipode.multiview_eval.ViewGroup` of at least two views (view 0 is seen; the
            others are the candidates).
        recursion: HEALPix level of the belief and of the fused distributions.
        approx: every view's approximation, in the belief, the gains and the fusion.
        sigma_px: the heatmap model's width of the gains, pixels (``None``: the Gaussian as uncertain
            as the first view's heatmaps, :func:`entropy_width_px`), a
            :class:`kipode.viewpoints.ViewpointWidths`, or one per object name (those of
            :func:`fit_viewpoint_widths`; the group's is taken).
        samples: rotations drawn from the belief for the gains.
        generator: for the draws.
        translation_steps, depth_steps, dense_max, relocate: the fused distributions' grid
            (:func:`kipode.multiview_eval.fused_distribution_for`; coarse-to-fine above ``dense_max``).

    Returns:
        A :class:`NextViewTrial`.
    """
    group = _check_group(group)
    if group.n_views < 2:
        raise ValueError(f"group: has {group.n_views} view; the next best view needs candidates")
    approx = parse_approximation(approx)
    grid = dict(translation_steps=translation_steps, depth_steps=depth_steps, dense_max=dense_max,
                relocate=relocate)
    belief = fused_distribution_for(group, 1, recursion, approx, **grid)
    views = group.views()
    first = group.cases[0]
    if isinstance(sigma_px, Mapping):
        if group.name not in sigma_px:
            raise ValueError(f"sigma_px: has widths of {sorted(sigma_px)}, not of the group's object "
                             f"{group.name!r}")
        sigma_px = sigma_px[group.name]
    sigma_px = entropy_width_px(first.log_heatmaps) if sigma_px is None else sigma_px
    gains = information_gains(belief, first.keypoints, views[1:], group.prior_position(1), sigma_px=sigma_px,
                              size=first.log_heatmaps.shape[-1], samples=samples, approx=approx,
                              generator=generator)  # (C,)
    lls = [float(fused_distribution_for(subgroup(group, (0, c)), 2, recursion, approx, **grid)
                 .log_likelihood(group.R))
           for c in range(1, group.n_views)]
    return NextViewTrial(group.name, gains, int(torch.argmax(gains)), torch.tensor(lls, dtype=torch.float64),
                         float(belief.log_likelihood(group.R)))
