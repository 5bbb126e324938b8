"""Pictures of training runs: one run's loss and validation meanLL (:func:`plot_history`), a staged
training joined end to end (:func:`plot_stage_history`), several methods' validation meanLL against
training time (:func:`plot_learning_curves`), and the meanLL of the target ablation (one-hot against
Gaussian targets of several widths, Sec. 3.2; :func:`plot_target_ablation`). :mod:`kipode.viz`
re-exports the first two.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from kipode._io import atomic_path
from kipode.distribution import LOG_UNIFORM, log_density_bound

__all__ = ["plot_history", "plot_stage_history", "plot_learning_curves", "plot_target_ablation"]


def _finish(ax, xlabel: str, ylabel: str, title: str | None) -> None:
    """The axes' labels, ticks, grid, legend and title in the lessons' sizes (8-10 pt)."""
    ax.set_xlabel(xlabel, fontsize=9)
    ax.set_ylabel(ylabel, fontsize=9)
    ax.tick_params(labelsize=8)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title, fontsize=10)


def plot_learning_curves(curves: Mapping[str, tuple[Sequence[float], Sequence[float]]], *,
                         uniform: float = LOG_UNIFORM, ax=None, xlabel: str = "training hours",
                         title: str | None = "validation meanLL against training time",
                         dpi: int | None = None) -> Figure:
    """Validation meanLL of several runs against their training time, on one clock.

    Args:
        curves: label -> ``(hours, mean_ll)``: two sequences of equal length, hours increasing.
        uniform: the uniform distribution's meanLL, ``-log(pi^2)``, drawn as a dotted line.
        ax: axes to draw into; a new figure by default.
        xlabel: the x axis' label (say which clock the hours are on).
        title: the axes' title (``None`` for none).
        dpi: resolution of a new figure (``rcParams["figure.dpi"]`` by default).

    Returns:
        The figure.

    Raises:
        ValueError: for no curves, or a curve whose two sequences differ in length or are empty.

    Example:
        >>> fig = plot_learning_curves({"a": ([0.1, 0.2], [-2.0, -1.0])})
        >>> [line.get_label() for line in fig.axes[0].get_lines()]
        ['a', 'uniform']
    """
    if not curves:
        raise ValueError("curves: give at least one label -> (hours, mean_ll)")
    if ax is None:
        fig, ax = plt.subplots(figsize=(6.4, 3.4), dpi=dpi, constrained_layout=True)
    else:
        fig = ax.figure
    for label, (hours, mean_ll) in curves.items():
        h, m = np.asarray(hours, dtype=float), np.asarray(mean_ll, dtype=float)
        if h.shape != m.shape or h.ndim != 1 or h.size == 0:
            raise ValueError(f"curves[{label!r}]: hours and mean_ll must be 1-D of one non-zero length, "
                             f"got shapes {h.shape} and {m.shape}")
        ax.plot(h, m, marker="o", ms=2.5, lw=1.2, label=label)
    ax.axhline(uniform, color="0.4", ls=":", lw=1, label="uniform")
    _finish(ax, xlabel, "validation meanLL (nats)", title)
    return fig


def plot_target_ablation(result: Mapping, *, uniform: float | None = None, ax=None,
                         title: str | None = "meanLL against the targets' width (same budget)",
                         dpi: int | None = None) -> Figure:
    """The target ablation of Sec. 3.2: test and validation meanLL against the targets' width.

    The Gaussian targets sit at ``log2(sigma)`` (0.5, 1, 2 px evenly spaced) joined by a line; the
    one-hot targets (``sigma = 0``, the paper's nearest-pixel class) are their own point, left of a
    dashed separator, since no width puts them on that axis. Small grey points are the objects'
    test meanLL; the dotted line is the uniform distribution's.

    Args:
        result: the ablation's record, e.g. ``json.load`` of ``data/models/ablation_targets.json``:
            ``{"targets": [{"sigma": px, "test_mean_ll": nats, "test_mean_ll_se": nats (optional,
            drawn as a bar), "val_mean_ll": nats (optional), "test_objects": {name: nats}
            (optional)}, ...], "uniform_ll": nats (optional)}``.
        uniform: the uniform meanLL line (default: ``result["uniform_ll"]``, else ``-log(pi^2)``).
        ax: axes to draw into; a new figure by default.
        title: the axes' title (``None`` for none).
        dpi: resolution of a new figure (``rcParams["figure.dpi"]`` by default).

    Returns:
        The figure.

    Raises:
        ValueError: ``result`` has no targets, a target lacks ``sigma`` or ``test_mean_ll``, a sigma
            is negative, or two targets share a sigma.

    Example:
        >>> fig = plot_target_ablation({"targets": [{"sigma": 0, "test_mean_ll": 1.0},
        ...                                         {"sigma": 1, "test_mean_ll": 2.0}]})
        >>> [ln.get_label() for ln in fig.axes[0].get_lines() if not ln.get_label().startswith("_")]
        ['Gaussian targets, test', 'one-hot targets, test', 'uniform']
    """
    targets = list(result.get("targets", [])) if isinstance(result, Mapping) else []
    if not targets:
        raise ValueError("result: needs a non-empty list result['targets'] of {'sigma', 'test_mean_ll', ...}")
    for i, t in enumerate(targets):
        missing = [k for k in ("sigma", "test_mean_ll") if k not in t]
        if missing:
            raise ValueError(f"result['targets'][{i}]: missing {missing}; has {sorted(t)}")
        if not float(t["sigma"]) >= 0:
            raise ValueError(f"result['targets'][{i}]['sigma']: must be >= 0 pixels, got {t['sigma']!r}")
    sigmas = [float(t["sigma"]) for t in targets]
    if len(set(sigmas)) != len(sigmas):
        raise ValueError(f"result['targets']: each sigma once, got {sigmas}")
    if uniform is None:
        uniform = float(result.get("uniform_ll", LOG_UNIFORM))
    gauss = sorted((t for t in targets if float(t["sigma"]) > 0), key=lambda t: float(t["sigma"]))
    hard = [t for t in targets if float(t["sigma"]) == 0]
    xs = [float(np.log2(float(t["sigma"]))) for t in gauss]
    x_hard = (min(xs) if xs else 0.0) - 1.5  # left of the narrowest Gaussian, off its axis
    if ax is None:
        fig, ax = plt.subplots(figsize=(5.2, 3.4), dpi=dpi, constrained_layout=True)
    else:
        fig = ax.figure
    points = [(x, t) for x, t in zip(xs, gauss)] + [(x_hard, t) for t in hard]
    # The objects first, so the overall points are drawn over them.
    objs = [(x, v) for x, t in points for v in t.get("test_objects", {}).values()]
    if objs:
        ax.plot(*zip(*objs), ls="none", marker=".", ms=4, color="0.65", label="test, per object")
    if gauss:
        ax.plot(xs, [t["test_mean_ll"] for t in gauss], "o-", color="C0", lw=1.5, ms=6,
                label="Gaussian targets, test")
    if hard:
        ax.plot([x_hard], [hard[0]["test_mean_ll"]], "s", color="C3", ms=7, label="one-hot targets, test")
    se = [(x, t["test_mean_ll"], t["test_mean_ll_se"]) for x, t in points
          if t.get("test_mean_ll_se") is not None]
    if se:  # a LineCollection: the bars are not among ax.get_lines()
        x_se, y_se, e_se = (np.asarray(v, dtype=float) for v in zip(*se))
        ax.vlines(x_se, y_se - e_se, y_se + e_se, color="k", lw=1.2, label="test +- 1 standard error")
    val = [(x, t["val_mean_ll"]) for x, t in points if t.get("val_mean_ll") is not None]
    if val:
        ax.plot(*zip(*val), ls="none", marker="D", ms=5, mfc="none", color="k", label="validation")
    ax.axhline(uniform, color="0.4", ls=":", lw=1, label="uniform")
    if hard and gauss:
        ax.axvline((x_hard + min(xs)) / 2, color="0.6", ls="--", lw=0.8, label="_separator")
    ax.set_xticks([x_hard] * bool(hard) + xs,
                  ["one-hot"] * bool(hard) + [f"{float(t['sigma']):g}" for t in gauss])
    ax.set_xlim(min(x for x, _ in points) - 0.6, max(x for x, _ in points) + 0.6)
    _finish(ax, "target: one-hot, or Gaussian of sigma (px, log scale)", "meanLL (nats)", title)
    return fig


def plot_history(history: Mapping, path, *, title: str = "kipode U-Net training",
                 loss_label: str = "loss, Eq. 7 (nats)"):
    """Draw a training run's loss (raw and smoothed) and validation meanLL against the step as a PNG.

    Draws on a bare :class:`~matplotlib.figure.Figure` (its own Agg canvas, no pyplot), so the
    backend of a notebook or GUI session is left alone and no figure lingers in pyplot's
    registry; the file is written atomically (:func:`kipode._io.atomic_path`).

    Args:
        history: ``{"train": [{"step", "loss", ...}], "val": [{"step", "mean_ll", "objects"}, ...],
            "entropy_floor": nats (optional), "val_recursion": int (optional)}``, the record of
            :func:`kipode.train.fit`.
        path: the PNG to write (a ``str`` or :class:`~pathlib.Path`); its folder is created.
        title: the figure's title.
        loss_label: the loss axis' label (an IPDF run: ``"IPDF query loss (nats)"``).

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    from pathlib import Path


    path = Path(path)
    fig = Figure(figsize=(10, 3.6), dpi=90)
    ax = fig.subplots(1, 2)
    tr = history.get("train", [])
    if tr:
        s = np.array([r["step"] for r in tr])
        loss = np.array([r["loss"] for r in tr])
        ax[0].plot(s, loss, color="0.7", lw=0.8, label="loss (per log interval)")
        k = max(1, len(loss) // 20)
        if len(loss) > k:
            smooth = np.convolve(loss, np.ones(k) / k, mode="valid")
            ax[0].plot(s[k - 1:], smooth, color="C0", lw=1.5, label=f"moving mean ({k})")
        floor = history.get("entropy_floor")
        if floor:
            ax[0].axhline(floor, color="k", ls=":", lw=1, label=f"target entropy {floor:.1f}")
        ax[0].legend(fontsize=8)
    ax[0].set_xlabel("step")
    ax[0].set_ylabel(loss_label)
    ax[0].set_title("training loss")
    va = history.get("val", [])
    if va:
        s = [r["step"] for r in va]
        # Markers on every curve: a short run validates once, and a line through one point draws nothing.
        ax[1].plot(s, [r["mean_ll"] for r in va], "o-", color="k", label="all objects")
        for name in va[-1].get("objects", {}):
            ax[1].plot(s, [r["objects"].get(name, np.nan) for r in va], ".-", lw=0.8, alpha=0.7, label=name)
        ax[1].axhline(LOG_UNIFORM, color="k", ls=":", lw=1, label=f"uniform {LOG_UNIFORM:.2f}")
        ax[1].legend(fontsize=8, ncol=2)
    ax[1].set_xlabel("step")
    ax[1].set_ylabel("meanLL")
    ax[1].set_title(f"validation meanLL (recursion {history.get('val_recursion', '?')})")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp)
    return path


def plot_stage_history(
    record: Mapping,
    *,
    stages: Sequence[int] | None = None,
    title: str | None = None,
    dpi: int | None = None,
) -> Figure:
    """A staged training on one axis: loss, validation meanLL and learning rate, stage by stage.

    Three panels above one another, sharing the axis of cumulative steps (training hours along the
    top): the training loss (Eq. 7, the mean per point of the record) beside each stage's floor,
    the entropy of its targets, and the uniform heatmaps' ``N log r^2`` when the record holds
    ``n_keypoints`` and ``crop_size``; the validation meanLL (all objects, and each object faintly)
    beside the uniform distribution's -2.29 and the grid's bound ``log(M / pi^2)`` at the validation
    recursion; the learning rate on a log scale. A dashed line marks where each stage begins and
    its number sits above it; the meanLL line is broken where the number of validation crops
    (``val_crops`` of a stage, when given) changes, since that is another validation set.

    Args:
        record: a joined history (:func:`kipode.history.join_histories`; ``data/models/default_stages.json``
            for the shipped model): ``{"stages": [{"stage", "start_step", "steps", ...}], "train":
            {"step", "hours", "stage", "loss", "lr"}, "val": {"step", "stage", "mean_ll", "objects"}}``.
        stages: draw only these stages (e.g. ``(7, 8)`` for the last two); all by default.
        title: the figure's title (``None`` for none).
        dpi: resolution of the figure (``rcParams["figure.dpi"]`` by default).

    Returns:
        The figure: ``fig.axes[:3]`` are the loss, meanLL and learning-rate panels (the top axis of
        hours is a child of the first).

    Example:
        >>> rec = {"stages": [{"stage": 1, "start_step": 0, "steps": 4, "entropy_floor": 45.4},
        ...                   {"stage": 2, "start_step": 4, "steps": 4, "entropy_floor": 6.6}],
        ...        "train": {"step": [2, 4, 6, 8], "hours": [0.1, 0.2, 0.3, 0.4], "stage": [1, 1, 2, 2],
        ...                  "loss": [90.0, 80.0, 70.0, 60.0], "lr": [1e-3, 1e-4, 1e-3, 1e-4]},
        ...        "val": {"step": [4, 8], "stage": [1, 2], "mean_ll": [1.0, 2.0], "objects": {}}}
        >>> f = plot_stage_history(rec)
        >>> [ax.get_ylabel() for ax in f.axes[:3]]
        ['loss, Eq. 7 (nats)', 'validation meanLL (nats)', 'learning rate']
    """
    import math

    info = {int(s["stage"]): s for s in record.get("stages", [])}
    tr, va = record.get("train", {}), record.get("val", {})
    if not info or not tr.get("step"):
        raise ValueError("record: expected 'stages' and 'train' records (kipode.history.join_histories)")
    wanted = sorted(info) if stages is None else sorted({int(s) for s in stages})
    missing = [s for s in wanted if s not in info]
    if missing or not wanted:
        raise ValueError(f"stages: expected some of {sorted(info)}, got {list(stages or [])}")
    t_stage = np.asarray(tr["stage"])
    keep = np.isin(t_stage, wanted)
    step = np.asarray(tr["step"], dtype=float)
    x0 = float(info[wanted[0]]["start_step"])
    x1 = float(info[wanted[-1]]["start_step"] + info[wanted[-1]]["steps"])

    fig = plt.figure(figsize=(8.0, 5.6), dpi=dpi)
    ax_loss, ax_val, ax_lr = fig.subplots(3, 1, sharex=True, gridspec_kw={"height_ratios": [1.2, 1.2, 0.8]})
    ax_loss.plot(step[keep], np.asarray(tr["loss"], dtype=float)[keep], color="C0", lw=1,
                 label="training loss")
    floors = [(info[s]["start_step"], info[s]["start_step"] + info[s]["steps"], info[s].get("entropy_floor"))
              for s in wanted]
    for k, (a, b, f) in enumerate(floors):
        if f is not None:
            ax_loss.plot([a, b], [f, f], color="k", ls=":", lw=1,
                         label="floor (the targets' entropy)" if k == 0 else None)
    top_loss = float(np.nanmax(np.asarray(tr["loss"], dtype=float)[keep]))
    n_kp, r = record.get("n_keypoints"), record.get("crop_size")
    u = n_kp * math.log(r**2) if n_kp and r else math.inf
    if top_loss > 0.8 * u:  # the uniform level, shown where the losses come near it (from random weights)
        ax_loss.axhline(u, color="C3", ls="--", lw=1, label=f"uniform heatmaps {u:.1f}")
        top_loss = max(top_loss, u)
    ax_loss.set_ylim(0.0, 1.12 * top_loss)
    ax_loss.set_ylabel("loss, Eq. 7 (nats)")
    ax_loss.legend(fontsize=8, loc="lower center", ncol=3)

    if va.get("step"):
        v_stage = np.asarray(va["stage"])
        v_keep = np.isin(v_stage, wanted)
        v_step = np.asarray(va["step"], dtype=float)
        crops = np.array([info[int(s)].get("val_crops", -1) for s in v_stage])
        # A new validation set starts a new segment: NaN between the two breaks the line.
        cut = np.flatnonzero(v_keep[1:] & v_keep[:-1] & (crops[1:] != crops[:-1])) + 1

        def broken(ys):
            ys = np.asarray([np.nan if y is None else y for y in ys], dtype=float)
            xs, ys = v_step[v_keep], ys[v_keep]
            idx = np.searchsorted(np.flatnonzero(v_keep), cut)
            return np.insert(xs, idx, np.nan), np.insert(ys, idx, np.nan)

        for name, ys in va.get("objects", {}).items():
            ax_val.plot(*broken(ys), ".-", lw=0.8, ms=3, alpha=0.6, label=name)
        ax_val.plot(*broken(va["mean_ll"]), "o-", color="k", lw=1.5, ms=3, label="all objects")
        ax_val.axhline(LOG_UNIFORM, color="0.4", ls=":", lw=1, label=f"uniform {LOG_UNIFORM:.2f}")
        rec = {info[s].get("val_recursion") for s in wanted} - {None}
        if len(rec) == 1:
            level = int(rec.pop())
            bound = log_density_bound(level)
            ax_val.axhline(bound, color="0.4", ls="--", lw=1, label=f"bound, recursion {level}: {bound:.2f}")
        low = np.nanmin(np.asarray([np.nan if y is None else y for y in va["mean_ll"]], dtype=float)[v_keep])
        ax_val.set_ylim(min(LOG_UNIFORM, low) - 2.2, None)  # room for the legend below the curves
        ax_val.legend(fontsize=8, ncol=4, loc="lower center")
    ax_val.set_ylabel("validation meanLL (nats)")

    ax_lr.plot(step[keep], np.asarray(tr["lr"], dtype=float)[keep], color="C2", lw=1)
    ax_lr.set_yscale("log")
    ax_lr.set_ylabel("learning rate")
    ax_lr.set_xlabel("step, counted on across the stages (dashed: a stage begins; its number at the top)")
    ax_lr.set_xlim(x0, x1)

    for s in wanted:
        a = info[s]["start_step"]
        for ax in (ax_loss, ax_val, ax_lr):
            if a > x0:
                ax.axvline(a, color="0.5", ls="--", lw=0.8)
        ax_loss.text(a + 0.5 * info[s]["steps"], 0.97, str(s), transform=ax_loss.get_xaxis_transform(),
                     ha="center", va="top", fontsize=9, fontweight="bold")
    hours = np.concatenate([[0.0], np.asarray(tr["hours"], dtype=float)])
    steps_h = np.concatenate([[0.0], step])
    top = ax_loss.secondary_xaxis("top", functions=(lambda x: np.interp(x, steps_h, hours),
                                                    lambda h: np.interp(h, hours, steps_h)))
    top.set_xlabel("training hours", fontsize=9)
    top.tick_params(labelsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig
