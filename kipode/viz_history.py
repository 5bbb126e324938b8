"""Pictures of training runs: validation meanLL of several methods against training time.

(The figures of one run's history, :func:`kipode.viz.plot_history` and
:func:`kipode.viz.plot_stage_history`, are in :mod:`kipode.viz`.)
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from kipode.distribution import LOG_UNIFORM

__all__ = ["plot_learning_curves"]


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
    ax.set_xlabel(xlabel, fontsize=9)
    ax.set_ylabel("validation meanLL (nats)", fontsize=9)
    ax.tick_params(labelsize=8)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title, fontsize=10)
    return fig
