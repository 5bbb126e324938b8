"""Tests of kipode.viz_history."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from kipode.distribution import LOG_UNIFORM  # noqa: E402
from kipode.viz_history import plot_learning_curves, plot_target_ablation  # noqa: E402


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


ABLATION = {"uniform_ll": LOG_UNIFORM, "targets": [
    {"sigma": 1.0, "test_mean_ll": 1.5, "test_mean_ll_se": 0.1, "val_mean_ll": 1.2,
     "test_objects": {"box": 1.0, "mug": 2.0}},
    {"sigma": 0.0, "test_mean_ll": 0.5, "val_mean_ll": 0.4, "test_objects": {"box": 0.2, "mug": 0.8}},
    {"sigma": 2.0, "test_mean_ll": 1.0, "val_mean_ll": None, "test_objects": {"box": 0.9, "mug": 1.1}},
    {"sigma": 0.5, "test_mean_ll": 1.8, "val_mean_ll": 1.7, "test_objects": {"box": 1.7, "mug": 1.9}}]}


def test_target_ablation_draws_gaussians_by_width_and_one_hot_apart():
    fig = plot_target_ablation(ABLATION)
    ax = fig.axes[0]
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    assert {"test, per object", "Gaussian targets, test", "one-hot targets, test", "validation",
            "uniform"} <= set(lines)
    gauss = lines["Gaussian targets, test"].get_xydata()
    assert np.allclose(gauss, [[-1, 1.8], [0, 1.5], [1, 1.0]])  # sorted by sigma, at log2(sigma)
    hard = lines["one-hot targets, test"].get_xydata()
    assert hard.shape == (1, 2) and hard[0, 1] == 0.5 and hard[0, 0] < gauss[:, 0].min()
    assert len(lines["validation"].get_xydata()) == 3  # sigma 2 has no validation value
    assert len(lines["test, per object"].get_xydata()) == 8
    assert np.allclose(lines["uniform"].get_ydata(), LOG_UNIFORM)
    assert [t.get_text() for t in ax.get_xticklabels()] == ["one-hot", "0.5", "1", "2"]
    (bars,) = [c for c in ax.collections if c.get_label() == "test +- 1 standard error"]
    assert np.allclose(bars.get_segments()[0], [[0, 1.4], [0, 1.6]])  # only sigma 1 has an SE


def test_target_ablation_without_one_hot_or_objects():
    fig = plot_target_ablation({"targets": [{"sigma": 1.0, "test_mean_ll": 1.0}]}, uniform=-3.0)
    labels = [ln.get_label() for ln in fig.axes[0].get_lines()]
    assert labels == ["Gaussian targets, test", "uniform"]
    assert np.allclose(fig.axes[0].get_lines()[-1].get_ydata(), -3.0)


def test_target_ablation_errors():
    with pytest.raises(ValueError, match="result"):
        plot_target_ablation({"targets": []})
    with pytest.raises(ValueError, match="targets'\\]\\[0\\]: missing \\['test_mean_ll'\\]"):
        plot_target_ablation({"targets": [{"sigma": 1.0}]})
    with pytest.raises(ValueError, match="sigma'\\]: must be >= 0"):
        plot_target_ablation({"targets": [{"sigma": -1.0, "test_mean_ll": 0.0}]})
    with pytest.raises(ValueError, match="each sigma once"):
        plot_target_ablation({"targets": [{"sigma": 1, "test_mean_ll": 0.0},
                                          {"sigma": 1.0, "test_mean_ll": 1.0}]})
