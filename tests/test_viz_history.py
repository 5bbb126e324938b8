"""Tests of kipode.viz_history."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from kipode.distribution import LOG_UNIFORM  # noqa: E402
from kipode.viz_history import plot_learning_curves  # noqa: E402


def test_learning_curves_draw_each_run_and_the_uniform_line():
    curves = {"kipode": ([0.1, 0.5, 1.0], [-1.0, 0.5, 1.5]), "ipdf": ([0.2, 0.4], [-2.2, -1.9])}
    fig = plot_learning_curves(curves)
    lines = fig.axes[0].get_lines()
    assert [ln.get_label() for ln in lines] == ["kipode", "ipdf", "uniform"]
    assert np.allclose(lines[1].get_xydata(), [[0.2, -2.2], [0.4, -1.9]])
    assert np.allclose(lines[2].get_ydata(), LOG_UNIFORM)


def test_learning_curves_errors():
    with pytest.raises(ValueError, match="at least one"):
        plot_learning_curves({})
    with pytest.raises(ValueError, match="curves\\['a'\\]"):
        plot_learning_curves({"a": ([0.1, 0.2], [1.0])})
