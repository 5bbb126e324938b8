"""Pictures: keypoint heatmaps, Mollweide rotation distributions, calibration and meanLL charts.

The only module of kipode that imports matplotlib (the core modules never do). Every function
takes plain tensors or arrays, draws into a new figure (or the axes / figure it is given) and
returns the :class:`matplotlib.figure.Figure`. A new figure takes matplotlib's
``rcParams["figure.dpi"]`` unless ``dpi`` is given, so a notebook sets its resolution once (the
lessons use 100 dpi); no text is drawn below 8 points.

Keypoints are named as in the paper, ``k_1 ... k_N``: heatmap channel ``c`` (0-based, as tensors
index it) holds ``p(k_{c+1} | I)``, and every label drawn here says ``k_{c+1}`` (:func:`keypoint_label`).

The Mollweide picture of a rotation distribution follows IPDF (Murphy et al. 2021) and the
paper's section 4: a rotation ``R`` is split as ``R = Rz(a) @ Ry(-b) @ Rx(c)``, so that its
first column -- the direction of the object's canonical x-axis in the camera frame -- has
longitude ``a`` and latitude ``b``, and ``c`` is the tilt about that axis. ``(a, b)`` is placed
on a Mollweide map, the tilt ``c`` sets the hue (a colour wheel in the corner reads it back),
and the probability sets the opacity, ``alpha = P / P_max`` (or the marker size). The true
rotation is drawn as a ring in the colour of its tilt. Cells below a small fraction of the
maximum are not drawn at all, which keeps recursion 5 (2.4 M cells) to a fraction of a second.

Example:
    >>> import torch
    >>> from kipode.viz import mollweide_coordinates
    >>> lon, lat, tilt = mollweide_coordinates(torch.eye(3))
    >>> [round(float(x), 4) for x in (lon, lat, tilt)]
    [0.0, 0.0, 0.0]
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import matplotlib.pyplot as plt
import numpy as np
import torch
from matplotlib.figure import Figure

from kipode._checks import as_tensor, check_finite, check_shape
from kipode.calibration import check_levels
from kipode.camera import project, transform_points
from kipode.distribution import LOG_UNIFORM, log_density_bound

__all__ = [
    "mollweide_coordinates",
    "plot_heatmaps",
    "plot_so3_distribution",
    "plot_reliability",
    "plot_mean_ll",
    "plot_recursion_sweep",
    "plot_history",
    "plot_stage_history",
    "figure_to_png",
    "plot_annotations",
    "keypoint_label",
    "plot_pose_figure",
]


def keypoint_label(channel: int) -> str:
    """The paper's name of the keypoint of heatmap channel ``channel`` (0-based): ``k_{channel + 1}``.

    TeX without the dollars, for matplotlib's mathtext (``f"${keypoint_label(c)}$"``) or a Markdown
    formula; the one place the lessons' keypoint naming, ``k_1 ... k_N``, is set.

    Example:
        >>> keypoint_label(0), keypoint_label(15)
        ('k_{1}', 'k_{16}')
    """
    return f"k_{{{int(channel) + 1}}}"


def figure_to_png(fig: Figure, *, dpi: int | None = None, close: bool = True) -> bytes:
    """PNG bytes of a figure (what the explorer's image widgets show); closes the figure by default."""
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi if dpi is not None else fig.dpi)
    if close:
        plt.close(fig)
    return buf.getvalue()


def mollweide_coordinates(R) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Longitude, latitude and tilt of rotations, as the Mollweide picture reads them.

    ``R = Rz(lon) @ Ry(-lat) @ Rx(tilt)``: ``R[..., :, 0]`` (the object's x-axis in the camera
    frame) has longitude ``lon`` and latitude ``lat``; ``tilt`` is the turn about that axis,
    measured from the frame whose y-axis lies in the equatorial plane.

    Args:
        R: rotation matrices, shape ``(*, 3, 3)``.

    Returns:
        ``(lon, lat, tilt)`` in radians, each of shape ``(*,)``: ``lon`` and ``tilt`` in
        ``[-pi, pi]``, ``lat`` in ``[-pi/2, pi/2]``. At the poles (``lat = +-pi/2``) the
        longitude is arbitrary and set to 0 by ``atan2``.

    Example:
        >>> Rz90 = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        >>> [round(float(x), 4) for x in mollweide_coordinates(Rz90)]
        [1.5708, 0.0, 0.0]
    """
    R = as_tensor(R, "R")
    check_shape(R, ("*", 3, 3), "R")
    x = R[..., :, 0]
    lon = torch.atan2(x[..., 1], x[..., 0])
    lat = torch.asin(x[..., 2].clamp(-1.0, 1.0))  # clamp: rounding can push |x_z| past 1
    # The frame A = Rz(lon) Ry(-lat) has A e_y = (-sin lon, cos lon, 0) and A e_z = x cross A e_y;
    # R e_y = cos(tilt) A e_y + sin(tilt) A e_z.
    ay = torch.stack([-torch.sin(lon), torch.cos(lon), torch.zeros_like(lon)], dim=-1)
    az = torch.linalg.cross(x, ay, dim=-1)
    ry = R[..., :, 1]
    tilt = torch.atan2((ry * az).sum(-1), (ry * ay).sum(-1))
    return lon, lat, tilt


def _tilt_colors(tilt: np.ndarray) -> np.ndarray:
    """RGBA colours for tilt angles (radians): the hue wheel, -pi and pi the same colour."""
    return plt.get_cmap("hsv")((np.asarray(tilt) + np.pi) / (2 * np.pi))


def _as_image(image) -> np.ndarray:
    """An (r, r, 3) float array in [0, 1] from a (3, r, r) float tensor or an (r, r, 3) array."""
    img = image.detach().cpu().numpy() if isinstance(image, torch.Tensor) else np.asarray(image)
    if img.ndim != 3 or (img.shape[0] != 3 and img.shape[-1] != 3):
        raise ValueError(f"image: expected shape (3, r, r) or (r, r, 3), got {tuple(img.shape)}")
    if img.shape[0] == 3 and img.shape[-1] != 3:
        img = img.transpose(1, 2, 0)
    if img.dtype == np.uint8:
        return img.astype(np.float32) / 255.0
    return np.clip(img.astype(np.float32), 0.0, 1.0)


def plot_heatmaps(
    image,
    log_heatmaps,
    keypoints_2d=None,
    channels: Sequence[int] = (0, 1, 2),
    *,
    reference_2d=None,
    dynamic_range: float = 12.0,
    fig: Figure | None = None,
    dpi: int | None = None,
) -> Figure:
    """An image crop beside the log marginal heatmaps of chosen keypoints (the paper's figure 1).

    Each panel is titled ``log p(k_i | I)`` with the paper's 1-based ``i = channel + 1``; one colour
    bar beside the last panel reads the scale, in nats below each panel's own maximum.

    Args:
        image: the crop, ``(3, r, r)`` float in ``[0, 1]`` or ``(r, r, 3)`` (float or uint8).
        log_heatmaps: log marginals ``log p(k_i | I)``, shape ``(N, r, r)`` (``[i, v, u]``).
        keypoints_2d: projected keypoints in crop pixels ``(u, v)``, shape ``(N, 2)``; keypoint
            ``i`` is marked with a cross on channel ``i`` and on the image. Optional.
        channels: which keypoints' heatmaps to show, one panel each.
        reference_2d: a second set of projections ``(N, 2)`` (e.g. the true pose when
            ``keypoints_2d`` is a turned one), marked with small circles. Optional.
        dynamic_range: nats below each channel's maximum that the colour scale spans (the colour
            bar runs from ``-dynamic_range`` to 0).
        fig: a figure to draw into (cleared first); a new one by default.
        dpi: resolution of a new figure (``rcParams["figure.dpi"]`` by default).

    Returns:
        The figure: ``1 + len(channels)`` panels in a row (``fig.axes``; the colour bar is a child
        axes of the last panel, so it is not among them).

    Example:
        >>> import torch
        >>> logh = torch.log_softmax(torch.randn(4, 16 * 16), -1).reshape(4, 16, 16)
        >>> f = plot_heatmaps(torch.rand(3, 16, 16), logh, torch.full((4, 2), 8.0), channels=(0, 3))
        >>> len(f.axes)
        3
    """
    img = _as_image(image)
    logh = as_tensor(log_heatmaps, "log_heatmaps")
    check_shape(logh, (None, None, None), "log_heatmaps")
    n, h, w = logh.shape
    if img.shape[:2] != (h, w):
        raise ValueError(f"image: its size {img.shape[:2]} differs from the heatmaps' {(h, w)}")
    channels = list(channels)
    bad = [c for c in channels if not (isinstance(c, (int, np.integer)) and 0 <= c < n)]
    if bad or not channels:
        raise ValueError(f"channels: expected indices in 0..{n - 1}, got {channels}")

    def _points(p, name):
        if p is None:
            return None
        p = as_tensor(p, name).double()
        check_shape(p, (n, 2), name)
        return p.detach().cpu().numpy()

    kp = _points(keypoints_2d, "keypoints_2d")
    ref = _points(reference_2d, "reference_2d")
    logh_np = logh.detach().cpu().double().numpy()

    if fig is None:
        fig = plt.figure(figsize=(2.2 * (1 + len(channels)), 2.4), dpi=dpi)
    else:
        fig.clear()
    axes = fig.subplots(1, 1 + len(channels), squeeze=False)[0]
    colors = plt.get_cmap("tab10")(np.arange(len(channels)) % 10)
    axes[0].imshow(img, interpolation="nearest")
    axes[0].set_title("crop", fontsize=9)
    for k, c in enumerate(channels):
        ax = axes[k + 1]
        top = float(np.max(logh_np[c]))
        ax.imshow(logh_np[c], cmap="magma", vmin=top - dynamic_range, vmax=top, interpolation="nearest")
        ax.set_title(rf"$\log p({keypoint_label(c)} \mid I)$", fontsize=9)
        for a in (ax, axes[0]):
            if ref is not None:
                a.plot(*ref[c], "o", mfc="none", mec="white", ms=7, mew=1.2)
            if kp is not None:
                a.plot(*kp[c], "+", color=colors[k], ms=9, mew=1.8)
    for ax in axes:
        ax.set_xlim(-0.5, w - 0.5)
        ax.set_ylim(h - 0.5, -0.5)
        ax.set_xticks([])
        ax.set_yticks([])
    # One colour bar for all panels: each is scaled to its own maximum, so they share "nats below it".
    # A child axes of the last panel (outside fig.axes), placed just right of it.
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    cax = axes[-1].inset_axes([1.04, 0.0, 0.06, 1.0])
    bar = fig.colorbar(ScalarMappable(Normalize(-dynamic_range, 0.0), cmap="magma"), cax=cax)
    bar.ax.tick_params(labelsize=8)
    bar.set_label("nats below the peak", fontsize=8)
    # Fixed margins (room for the titles and the colour bar); tight_layout would cost a draw per call.
    fig.subplots_adjust(left=0.01, right=1.0 - 0.75 / fig.get_figwidth(), bottom=0.02, top=0.86, wspace=0.04)
    return fig


def plot_annotations(
    image,
    records: Sequence,
    keypoints: Mapping[int, torch.Tensor] | None = None,
    names: Mapping[int, str] | None = None,
    *,
    ax=None,
    dpi: int | None = None,
) -> Figure:
    """A full image with its annotated instances: whole and visible boxes, projected keypoints, names.

    Args:
        image: the image, ``(H, W, 3)`` uint8 or float in ``[0, 1]`` (``BopRecord.rgb``).
        records: the instances to draw, each with ``obj_id``, ``R`` (3, 3), ``t`` (3,) metres,
            ``K`` (3, 3), ``bbox_obj`` and ``bbox_visib`` (``[x, y, w, h]`` pixels) and
            ``visib_fract`` (``kipode.data.bop.BopRecord``).
        keypoints: obj_id -> ``(N, 3)`` object-frame keypoints, metres, projected at the true pose
            as dots; optional.
        names: obj_id -> name for the labels (default ``obj_<id>``).
        ax: axes to draw into (a new figure by default).
        dpi: resolution of a new figure (``rcParams["figure.dpi"]`` by default).

    Returns:
        The figure.
    """
    from matplotlib.patches import Rectangle


    img = np.asarray(image)
    if img.ndim != 3 or img.shape[-1] != 3:
        raise ValueError(f"image: expected shape (H, W, 3), got {tuple(img.shape)}")
    h, w = img.shape[:2]
    if ax is None:
        fig = plt.figure(figsize=(6.4 * w / max(w, h), 6.4 * h / max(w, h)), dpi=dpi)
        ax = fig.add_axes([0, 0, 1, 1])
    fig = ax.figure
    ax.imshow(img if img.dtype == np.uint8 else np.clip(img, 0, 1))
    colors = plt.get_cmap("tab10")
    for k, rec in enumerate(records):
        c = colors(k % 10)
        x, y, bw, bh = (float(v) for v in rec.bbox_obj)
        ax.add_patch(Rectangle((x - 0.5, y - 0.5), bw, bh, fill=False, ec=c, lw=1.0, ls="--"))
        x, y, bw, bh = (float(v) for v in rec.bbox_visib)
        if bw > 0:
            ax.add_patch(Rectangle((x - 0.5, y - 0.5), bw, bh, fill=False, ec=c, lw=1.6))
        label = (names or {}).get(int(rec.obj_id), f"obj_{int(rec.obj_id)}")
        ax.text(x, y - 3, f"{label} {100 * float(rec.visib_fract):.0f}%", color="white", fontsize=8,
                bbox={"facecolor": c, "alpha": 0.8, "pad": 1, "lw": 0})
        if keypoints is not None and int(rec.obj_id) in keypoints:
            kp = torch.as_tensor(keypoints[int(rec.obj_id)], dtype=torch.float64)
            uv = project(transform_points(torch.as_tensor(rec.R), torch.as_tensor(rec.t), kp),
                         torch.as_tensor(rec.K)).numpy()  # (N, 2) image pixels
            ax.plot(uv[:, 0], uv[:, 1], ".", color=c, ms=3)
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_axis_off()
    return fig


def _draw_colorwheel(fig: Figure, rect: Sequence[float]) -> None:
    """A small ring reading the hue back as the tilt angle."""
    ax = fig.add_axes(rect, projection="polar")
    theta = np.linspace(-np.pi, np.pi, 181)
    radius = np.array([0.6, 1.0])
    tt, _ = np.meshgrid(theta, radius)
    ax.pcolormesh(theta, radius, tt[:-1, :-1], cmap="hsv", vmin=-np.pi, vmax=np.pi, shading="flat")
    ax.set_yticks([])
    ax.set_xticks([0, np.pi / 2, np.pi, 3 * np.pi / 2])
    ax.set_xticklabels(["0", "90", "180", "-90"], fontsize=8)
    ax.tick_params(pad=-2)
    ax.spines["polar"].set_visible(False)
    ax.text(0, 0, "tilt", ha="center", va="center", fontsize=8)


def plot_so3_distribution(
    rotations,
    probabilities,
    rotation_true=None,
    ax=None,
    *,
    rotation_query=None,
    encoding: str = "alpha",
    threshold: float = 1e-2,
    max_points: int = 40000,
    marker_size: float | None = None,
    show_colorwheel: bool = True,
    title: str | None = None,
    dpi: int | None = None,
) -> Figure:
    """The Mollweide picture of a rotation distribution, as IPDF and the paper draw it.

    Each cell's canonical x-axis direction is a point at (longitude, latitude), its tilt about
    that axis the hue, its probability the opacity ``alpha = P / P_max`` (``encoding="alpha"``,
    the paper) or the marker area (``encoding="size"``, IPDF). Only cells with
    ``P >= threshold * P_max`` are drawn, at most ``max_points`` of them (the most probable),
    so a recursion-5 grid draws in well under a second.

    Args:
        rotations: the grid, shape ``(M, 3, 3)``.
        probabilities: the mass (or any non-negative weight) of each cell, shape ``(M,)``.
        rotation_true: the ground truth ``(3, 3)``, drawn as a ring in its tilt's colour. Optional.
        ax: a Mollweide axes to draw into (``projection="mollweide"``); a new figure by default.
        rotation_query: another rotation ``(3, 3)`` to mark with a black cross (e.g. the pose
            the explorer's sliders point at). Optional.
        encoding: ``"alpha"`` or ``"size"``.
        threshold: fraction of the maximum below which cells are not drawn, in ``[0, 1)``.
        max_points: the most cells drawn.
        marker_size: marker area in points^2 (the largest one for ``"size"``); chosen from the
            grid size by default.
        show_colorwheel: draw the hue-to-tilt legend.
        title: an axes title. Optional.
        dpi: resolution of a new figure (``rcParams["figure.dpi"]`` by default).

    Returns:
        The figure.

    Example:
        >>> import torch
        >>> from kipode.viz import plot_so3_distribution
        >>> R = torch.linalg.qr(torch.randn(500, 3, 3)).Q
        >>> R = R * torch.linalg.det(R)[:, None, None]  # proper rotations
        >>> f = plot_so3_distribution(R, torch.rand(500), rotation_true=R[0])
        >>> f.axes[0].name
        'mollweide'
    """
    R = as_tensor(rotations, "rotations")
    check_shape(R, (None, 3, 3), "rotations")
    P = as_tensor(probabilities, "probabilities").to(torch.float64)
    check_shape(P, (R.shape[0],), "probabilities")
    check_finite(P, "probabilities")
    if bool((P < 0).any()):
        raise ValueError("probabilities: must be non-negative")
    p_max = float(P.max()) if P.numel() else 0.0
    if p_max <= 0:
        raise ValueError("probabilities: all zero, nothing to draw")
    if encoding not in ("alpha", "size"):
        raise ValueError(f"encoding: expected 'alpha' or 'size', got {encoding!r}")
    if not 0 <= threshold < 1:
        raise ValueError(f"threshold: expected a fraction in [0, 1), got {threshold}")
    if max_points < 1:
        raise ValueError(f"max_points: must be positive, got {max_points}")

    keep = torch.nonzero(P >= threshold * p_max).squeeze(-1)
    if keep.numel() > max_points:
        keep = keep[torch.topk(P[keep], max_points).indices]
    keep = keep[torch.argsort(P[keep])]  # most probable drawn last, on top
    lon, lat, tilt = (c.detach().cpu().numpy() for c in mollweide_coordinates(R[keep].double()))
    rel = (P[keep] / p_max).cpu().numpy()

    if ax is None:
        fig = plt.figure(figsize=(6.4, 3.6), dpi=dpi)
        ax = fig.add_subplot(111, projection="mollweide")
    else:
        if getattr(ax, "name", None) != "mollweide":
            raise ValueError("ax: must be a Mollweide axes, e.g. fig.add_subplot(projection='mollweide')")
        fig = ax.figure
    if marker_size is None:
        # About one marker per cell's footprint at the grid's own spacing, never below a point.
        marker_size = max(1.0, 2.0e4 / max(R.shape[0], 1) ** (2 / 3) * 4)
    colors = _tilt_colors(tilt)
    if encoding == "alpha":
        colors[:, 3] = rel
        sizes = marker_size
    else:
        sizes = marker_size * rel
    ax.scatter(lon, lat, s=sizes, c=colors, linewidths=0, rasterized=True)
    if rotation_true is not None:
        Rt = as_tensor(rotation_true, "rotation_true").double()
        check_shape(Rt, (3, 3), "rotation_true")
        tl, tb, tc = (float(c) for c in mollweide_coordinates(Rt))
        ax.scatter([tl], [tb], s=260, facecolors="none", edgecolors=[_tilt_colors(tc)], linewidths=2.2)
        ax.scatter([tl], [tb], s=340, facecolors="none", edgecolors="black", linewidths=0.6)
    if rotation_query is not None:
        Rq = as_tensor(rotation_query, "rotation_query").double()
        check_shape(Rq, (3, 3), "rotation_query")
        ql, qb, _ = (float(c) for c in mollweide_coordinates(Rq))
        ax.scatter([ql], [qb], s=70, marker="x", c="black", linewidths=1.6)
    ax.grid(True, linewidth=0.4, alpha=0.5)
    ax.set_xticklabels([])
    ax.tick_params(labelsize=8)
    if title:
        ax.set_title(title, fontsize=9)
    if show_colorwheel:
        _draw_colorwheel(fig, [0.80, 0.05, 0.12, 0.21])
    return fig


def _sorted_levels(levels) -> np.ndarray:
    return np.asarray(check_levels(levels), dtype=float)


def plot_reliability(
    levels: Sequence[float],
    coverages_by_method: Mapping[str, Sequence[float]],
    *,
    ax=None,
    title: str | None = "calibration of the credible regions",
    dpi: int | None = None,
) -> Figure:
    """A reliability diagram: observed coverage of the highest-density regions against their level.

    A calibrated method lies on the diagonal; a conservative one (what the paper wants from
    Eq. 6) lies on or above it, in the shaded half; an overconfident one falls below.

    Args:
        levels: credible levels, e.g. ``(0.5, 0.9, 0.95)``.
        coverages_by_method: method name -> coverage at each level (same length as ``levels``).
        ax: axes to draw into; a new figure by default.
        title: the axes title (``None`` for none).
        dpi: resolution of a new figure (``rcParams["figure.dpi"]`` by default).

    Returns:
        The figure.

    Example:
        >>> f = plot_reliability([0.5, 0.9], {"coupled": [0.8, 1.0], "independent": [0.1, 0.2]})
        >>> len(f.axes[0].lines) >= 3
        True
    """
    lv = _sorted_levels(levels)
    if not coverages_by_method:
        raise ValueError("coverages_by_method: needs at least one method")
    if ax is None:
        fig = plt.figure(figsize=(3.6, 3.4), dpi=dpi)
        ax = fig.add_subplot(111)
    else:
        fig = ax.figure
    ax.fill_between([0, 1], [0, 1], [1, 1], color="0.92", zorder=0, label="conservative")
    ax.plot([0, 1], [0, 1], "--", color="0.4", lw=1, label="calibrated")
    for name, cov in coverages_by_method.items():
        cv = np.asarray(list(cov), dtype=float)
        if cv.shape != lv.shape:
            raise ValueError(f"coverages_by_method[{name!r}]: expected {lv.size} values, got {cv.size}")
        order = np.argsort(lv)
        ax.plot(lv[order], cv[order], "o-", ms=4, label=str(name))
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("credible level")
    ax.set_ylabel("coverage (fraction of truths inside)")
    ax.legend(fontsize=8, loc="upper left")  # the usual levels (0.5+) leave it free
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return fig


def plot_mean_ll(
    per_object: Mapping[str, float] | Mapping[str, Mapping[str, float]],
    uniform: float = LOG_UNIFORM,
    upper_bound: float | None = None,
    *,
    ax=None,
    title: str | None = "meanLL per object",
    dpi: int | None = None,
) -> Figure:
    """A bar chart of meanLL per object beside the uniform baseline and the upper bound.

    Bars below the uniform distribution's -2.29 are red (as the paper's table marks them).

    Args:
        per_object: object name -> meanLL, or method name -> (object name -> meanLL) for
            grouped bars.
        uniform: the uniform distribution's log-likelihood, ``-log(pi^2)``.
        upper_bound: ``log(M / pi^2)`` of the grid, drawn as a dashed line. Optional.
        ax: axes to draw into; a new figure by default.
        title: the axes title (``None`` for none).
        dpi: resolution of a new figure (``rcParams["figure.dpi"]`` by default).

    Returns:
        The figure.

    Example:
        >>> f = plot_mean_ll({"box": 5.1, "bowl": -3.0}, upper_bound=8.2)
        >>> len(f.axes[0].patches)
        2
    """
    if not per_object:
        raise ValueError("per_object: needs at least one object")
    first = next(iter(per_object.values()))
    groups = dict(per_object) if isinstance(first, Mapping) else {"": dict(per_object)}
    names: list[str] = []
    for g in groups.values():
        names += [n for n in g if n not in names]
    if ax is None:
        fig = plt.figure(figsize=(max(3.2, 0.55 * len(names) * max(1, len(groups)) + 1.5), 3.0), dpi=dpi)
        ax = fig.add_subplot(111)
    else:
        fig = ax.figure
    x = np.arange(len(names))
    width = 0.8 / len(groups)
    for k, (gname, vals) in enumerate(groups.items()):
        ys = np.array([float(vals.get(n, np.nan)) for n in names])
        offs = x - 0.4 + width * (k + 0.5)
        bars = ax.bar(offs, ys, width=width * 0.95, label=gname or None)
        for b, y in zip(bars, ys):
            if np.isfinite(y) and y < uniform:
                b.set_color("tab:red")
    ax.axhline(uniform, color="0.3", lw=1, ls=":", label=f"uniform {uniform:.2f}")
    if upper_bound is not None:
        ax.axhline(upper_bound, color="0.3", lw=1, ls="--", label=f"upper bound {upper_bound:.1f}")
    ax.axhline(0.0, color="black", lw=0.5)
    ax.set_xticks(x)
    ax.set_xticklabels(names, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("meanLL (nats)")
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return fig


def plot_recursion_sweep(
    recursions: Sequence[int],
    mean_lls: Sequence[float] | Mapping[str, Sequence[float]],
    upper_bounds: Sequence[float] | None = None,
    *,
    uniform: float = LOG_UNIFORM,
    ax=None,
    title: str | None = "meanLL against HEALPix recursion",
    dpi: int | None = None,
) -> Figure:
    """meanLL against the grid's recursion with the theoretical upper bound (the paper's figure).

    Args:
        recursions: the levels, e.g. ``(2, 3, 4, 5)``.
        mean_lls: the meanLL at each level, or method name -> meanLL at each level.
        upper_bounds: ``log(M / pi^2)`` at each level; computed from ``recursions`` by default.
        uniform: the uniform distribution's log-likelihood.
        ax: axes to draw into; a new figure by default.
        title: the axes title (``None`` for none).
        dpi: resolution of a new figure (``rcParams["figure.dpi"]`` by default).

    Returns:
        The figure; the x tick labels give the recursion and the number of grid cells.

    Example:
        >>> f = plot_recursion_sweep([2, 3], [3.0, 4.0])
        >>> [t.get_text() for t in f.axes[0].get_xticklabels()]
        ['2\\n4608', '3\\n36864']
    """
    rs = [int(r) for r in recursions]
    if not rs or any(r < 0 for r in rs):
        raise ValueError(f"recursions: expected non-negative levels, got {list(recursions)}")
    series = dict(mean_lls) if isinstance(mean_lls, Mapping) else {"meanLL": mean_lls}
    if upper_bounds is None:
        upper_bounds = [log_density_bound(r) for r in rs]
    if len(upper_bounds) != len(rs):
        raise ValueError(f"upper_bounds: expected {len(rs)} values, got {len(upper_bounds)}")
    if ax is None:
        fig = plt.figure(figsize=(4.2, 3.2), dpi=dpi)
        ax = fig.add_subplot(111)
    else:
        fig = ax.figure
    ax.plot(rs, upper_bounds, "k--", lw=1, label="upper bound log(M/pi^2)")
    ax.axhline(uniform, color="0.4", lw=1, ls=":", label=f"uniform {uniform:.2f}")
    for name, ys in series.items():
        ys = [float(y) for y in ys]
        if len(ys) != len(rs):
            raise ValueError(f"mean_lls[{name!r}]: expected {len(rs)} values, got {len(ys)}")
        ax.plot(rs, ys, "o-", label=str(name))
    ax.set_xticks(rs)
    ax.set_xticklabels([f"{r}\n{72 * 8**r}" for r in rs])
    ax.set_xlabel("HEALPix recursion (grid cells)")
    ax.set_ylabel("meanLL (nats)")
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return fig


def plot_pose_figure(
    rows: Sequence[Mapping],
    channels: Sequence[int] = (0, 1, 2),
    *,
    dynamic_range: float = 12.0,
    dpi: int | None = None,
) -> Figure:
    """The paper's Figure 1: rows of a crop, the log-heatmaps of some keypoints and the rotation distribution.

    One row per image, as the paper composes it: the crop, ``log p(k_i | I)`` of each keypoint in
    ``channels`` (scaled like :func:`plot_heatmaps`: ``dynamic_range`` nats below each panel's own
    maximum, one colour bar for all), and the Mollweide picture of the rotation distribution
    (:func:`plot_so3_distribution`, one colour wheel for the figure). Keypoints are named
    ``k_1 ... k_N`` (:func:`keypoint_label`).

    Args:
        rows: one mapping per row with ``"image"`` (``(3, r, r)`` or ``(r, r, 3)``), ``"log_heatmaps"``
            ``(N, r, r)``, ``"rotations"`` ``(M, 3, 3)`` and ``"probabilities"`` ``(M,)`` (a
            distribution's ``grid`` and ``mass``); optional ``"keypoints_2d"`` ``(N, 2)`` (crop
            pixels, marked with crosses), ``"rotation_true"`` ``(3, 3)`` (ringed on the map),
            ``"label"`` (beside the crop) and ``"title"`` (above the map).
        channels: the keypoints whose heatmaps are drawn, 0-based channel indices.
        dynamic_range: nats below each heatmap's maximum that its colour scale spans.
        dpi: resolution (``rcParams["figure.dpi"]`` by default).

    Returns:
        The figure: per row ``1 + len(channels)`` image axes and one Mollweide axes, then the colour
        bar and the colour wheel (beside the last row's map).

    Example:
        >>> import torch
        >>> logh = torch.log_softmax(torch.randn(4, 16 * 16), -1).reshape(4, 16, 16)
        >>> R = torch.linalg.qr(torch.randn(50, 3, 3, dtype=torch.float64)).Q
        >>> R = R * torch.linalg.det(R)[:, None, None]  # proper rotations
        >>> row = {"image": torch.rand(3, 16, 16), "log_heatmaps": logh, "rotations": R,
        ...        "probabilities": torch.rand(50), "label": "box"}
        >>> f = plot_pose_figure([row, row], channels=(0, 3))
        >>> sum(ax.name == "mollweide" for ax in f.axes), f.axes[1].get_title()
        (2, '$\\\\log p(k_{1} \\\\mid I)$')
    """
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    rows = list(rows)
    if not rows:
        raise ValueError("rows: empty, give at least one row")
    channels = list(channels)
    if not channels:
        raise ValueError("channels: empty, give at least one keypoint channel")
    need = ("image", "log_heatmaps", "rotations", "probabilities")
    for k, row in enumerate(rows):
        missing = [key for key in need if key not in row]
        if missing:
            raise ValueError(f"rows: row {k} lacks {missing}; each row needs {list(need)}")
    n_col = 1 + len(channels)
    width = 1.55 * n_col + 0.95 + 3.1 + 0.75
    fig = plt.figure(figsize=(width, 0.25 + 1.75 * len(rows)), dpi=dpi)
    # columns: crop, heatmaps, colour bar, a gap (the map's latitude labels), the map, the colour wheel
    grid = fig.add_gridspec(len(rows), n_col + 4, width_ratios=[1.0] * n_col + [0.07, 0.55, 2.0, 0.48],
                            left=0.03, right=0.995, bottom=0.02, top=1.0 - 0.3 / fig.get_figheight(),
                            wspace=0.05, hspace=0.12)
    colors = plt.get_cmap("tab10")(np.arange(len(channels)) % 10)
    norm = Normalize(-dynamic_range, 0.0)
    for k, row in enumerate(rows):
        img = _as_image(row["image"])
        logh = as_tensor(row["log_heatmaps"], "log_heatmaps")
        check_shape(logh, (None, None, None), "log_heatmaps")
        n, h, w = logh.shape
        if img.shape[:2] != (h, w):
            raise ValueError(f"rows: row {k}'s image {img.shape[:2]} differs from its heatmaps' {(h, w)}")
        bad = [c for c in channels if not (isinstance(c, (int, np.integer)) and 0 <= c < n)]
        if bad:
            raise ValueError(f"channels: expected indices in 0..{n - 1}, got {channels}")
        logh_np = logh.detach().cpu().double().numpy()
        kp = row.get("keypoints_2d")
        if kp is not None:
            kp = as_tensor(kp, "keypoints_2d").double()
            check_shape(kp, (n, 2), "keypoints_2d")
            kp = kp.detach().cpu().numpy()
        axes = [fig.add_subplot(grid[k, j]) for j in range(n_col)]
        axes[0].imshow(img, interpolation="nearest")
        if row.get("label"):
            axes[0].set_ylabel(str(row["label"]), fontsize=9)
        for j, c in enumerate(channels):
            ax = axes[j + 1]
            top = float(np.max(logh_np[c]))
            ax.imshow(logh_np[c] - top, cmap="magma", norm=norm, interpolation="nearest")
            if k == 0:
                ax.set_title(rf"$\log p({keypoint_label(c)} \mid I)$", fontsize=9)
            if kp is not None:
                for a in (ax, axes[0]):
                    a.plot(*kp[c], "+", color=colors[j], ms=8, mew=1.6)
        if k == 0:
            axes[0].set_title("crop", fontsize=9)
        for ax in axes:
            ax.set_xlim(-0.5, w - 0.5)
            ax.set_ylim(h - 0.5, -0.5)
            ax.set_xticks([])
            ax.set_yticks([])
        moll = fig.add_subplot(grid[k, n_col + 2], projection="mollweide")
        plot_so3_distribution(row["rotations"], row["probabilities"], rotation_true=row.get("rotation_true"),
                              ax=moll, show_colorwheel=False, title=row.get("title"))
    cax = fig.add_subplot(grid[:, n_col])
    bar = fig.colorbar(ScalarMappable(norm, cmap="magma"), cax=cax)
    bar.ax.tick_params(labelsize=8)
    bar.set_label("nats below each heatmap's peak", fontsize=8)
    box = grid[len(rows) - 1, n_col + 3].get_position(fig)  # beside the last map
    side = min(box.width * width, 0.75)  # inches
    h = side / fig.get_figheight()
    _draw_colorwheel(fig, [box.x0, box.y0 + 0.5 * (box.height - h), side / width, h])  # centred in the row
    return fig


# The figures of training runs live in kipode.viz_history; kipode.viz offers them too.
from kipode.viz_history import plot_history, plot_stage_history  # noqa: E402
