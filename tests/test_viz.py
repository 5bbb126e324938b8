import math

import matplotlib
import numpy as np
import pytest
import torch

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from kipode import ShapeError  # noqa: E402
from kipode.so3 import healpix_grid, random_rotations  # noqa: E402
from kipode.viz import (  # noqa: E402
    figure_to_png,
    mollweide_coordinates,
    plot_heatmaps,
    plot_mean_ll,
    plot_recursion_sweep,
    plot_reliability,
    plot_so3_distribution,
)
from tests.helpers import BATCH_SHAPES, FLOAT_DTYPES


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def _axis_rot(axis: int, a: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(a), torch.sin(a)
    o, z = torch.ones_like(a), torch.zeros_like(a)
    if axis == 0:
        m = [o, z, z, z, c, -s, z, s, c]
    elif axis == 1:
        m = [c, z, s, z, o, z, -s, z, c]
    else:
        m = [c, -s, z, s, c, z, z, z, o]
    return torch.stack(m, -1).reshape(*a.shape, 3, 3)


@pytest.mark.parametrize("batch", BATCH_SHAPES)
@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_mollweide_coordinates_reassemble_the_rotation(batch, dtype):
    """R = Rz(lon) Ry(-lat) Rx(tilt) for random rotations, and the x-axis has (lon, lat)."""
    g = torch.Generator().manual_seed(0)
    n = int(np.prod(batch)) if batch else 1
    R = random_rotations(n, generator=g, dtype=dtype).reshape(*batch, 3, 3)
    lon, lat, tilt = mollweide_coordinates(R)
    assert lon.shape == batch and lon.dtype == dtype
    back = _axis_rot(2, lon) @ _axis_rot(1, -lat) @ _axis_rot(0, tilt)
    tol = 1e-5 if dtype == torch.float32 else 1e-10
    torch.testing.assert_close(back, R, atol=tol, rtol=0)
    x = R[..., :, 0]
    torch.testing.assert_close(torch.cos(lat) * torch.cos(lon), x[..., 0], atol=tol, rtol=0)
    assert bool((lat.abs() <= math.pi / 2).all()) and bool((tilt.abs() <= math.pi).all())


def test_mollweide_tilt_is_a_turn_about_the_x_axis():
    """Turning about the object's own x-axis moves only the tilt, by the same angle."""
    R0 = random_rotations(1, generator=torch.Generator().manual_seed(3), dtype=torch.float64)[0]
    lon0, lat0, tilt0 = mollweide_coordinates(R0)
    R1 = R0 @ _axis_rot(0, torch.tensor(0.7, dtype=torch.float64))
    lon1, lat1, tilt1 = mollweide_coordinates(R1)
    torch.testing.assert_close((lon1, lat1), (lon0, lat0))
    assert math.isclose(float((tilt1 - tilt0 + math.pi) % (2 * math.pi) - math.pi), 0.7, abs_tol=1e-9)


def test_mollweide_coordinates_reject_bad_shape():
    with pytest.raises(ShapeError, match="R"):
        mollweide_coordinates(torch.zeros(4, 3))


def _peaked(grid: torch.Tensor, centre: torch.Tensor, kappa: float) -> torch.Tensor:
    cos = ((grid * centre).sum((-1, -2)) - 1) / 2  # cos of the angle to the centre
    w = torch.exp(kappa * (cos - 1))
    return w / w.sum()


def test_plot_so3_distribution_draws_only_the_likely_cells():
    grid = healpix_grid(2, dtype=torch.float64)
    P = _peaked(grid, grid[100], kappa=40.0)
    fig = plot_so3_distribution(grid, P, rotation_true=grid[100], threshold=0.01)
    ax = fig.axes[0]
    assert ax.name == "mollweide"
    drawn = ax.collections[0].get_offsets().shape[0]
    assert drawn == int((P >= 0.01 * P.max()).sum()) and 0 < drawn < grid.shape[0]
    alphas = ax.collections[0].get_facecolors()[:, 3]
    assert math.isclose(float(alphas.max()), 1.0) and float(alphas.min()) >= 0.01 - 1e-9
    # the most probable cell is drawn last (on top), at the truth's coordinates
    lon, lat, _ = mollweide_coordinates(grid[100])
    np.testing.assert_allclose(ax.collections[0].get_offsets()[-1], [float(lon), float(lat)], atol=1e-9)
    png = figure_to_png(fig)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_so3_distribution_caps_points_and_encodes_size():
    grid = healpix_grid(3)
    P = torch.ones(grid.shape[0])
    fig = plot_so3_distribution(grid, P, max_points=500, encoding="size", marker_size=10.0,
                                show_colorwheel=False)
    coll = fig.axes[0].collections[0]
    assert coll.get_offsets().shape[0] == 500
    np.testing.assert_allclose(coll.get_sizes(), 10.0)
    assert len(fig.axes) == 1


def test_plot_so3_distribution_into_given_axes_and_errors():
    grid = healpix_grid(1)
    fig = Figure()
    ax = fig.add_subplot(projection="mollweide")
    out = plot_so3_distribution(grid, torch.rand(576), ax=ax, rotation_query=grid[0])
    assert out is fig
    with pytest.raises(ValueError, match="ax"):
        plot_so3_distribution(grid, torch.rand(576), ax=Figure().add_subplot())
    with pytest.raises(ShapeError, match="probabilities"):
        plot_so3_distribution(grid, torch.rand(5))
    with pytest.raises(ValueError, match="non-negative"):
        plot_so3_distribution(grid, -torch.rand(576))
    with pytest.raises(ValueError, match="all zero"):
        plot_so3_distribution(grid, torch.zeros(576))
    with pytest.raises(ValueError, match="encoding"):
        plot_so3_distribution(grid, torch.rand(576), encoding="colour")


def test_plot_heatmaps_marks_the_keypoints():
    r, n = 24, 5
    logh = torch.log_softmax(torch.randn(n, r * r, generator=torch.Generator().manual_seed(0)), -1)
    logh = logh.reshape(n, r, r)
    kp = torch.tensor([[3.0, 4.0], [10.0, 12.0], [20.0, 2.0], [0.0, 0.0], [5.0, 5.0]])
    fig = plot_heatmaps(torch.rand(3, r, r), logh, kp, channels=(1, 2), reference_2d=kp + 1)
    assert len(fig.axes) == 3
    ax1 = fig.axes[1]
    (ref_line, kp_line) = ax1.lines
    np.testing.assert_allclose(kp_line.get_xydata()[0], kp[1].numpy())
    np.testing.assert_allclose(ref_line.get_xydata()[0], kp[1].numpy() + 1)
    # the image panel marks every chosen keypoint
    assert len(fig.axes[0].lines) == 4
    shown = ax1.images[0].get_array()
    np.testing.assert_allclose(np.asarray(shown), logh[1].double().numpy())
    # numpy HWC uint8 images work too
    plot_heatmaps(np.zeros((r, r, 3), dtype=np.uint8), logh, channels=(0,))


def test_plot_heatmaps_rejects_bad_input():
    logh = torch.zeros(3, 8, 8)
    with pytest.raises(ValueError, match="channels"):
        plot_heatmaps(torch.rand(3, 8, 8), logh, channels=(3,))
    with pytest.raises(ValueError, match="image"):
        plot_heatmaps(torch.rand(3, 9, 9), logh)
    with pytest.raises(ShapeError, match="keypoints_2d"):
        plot_heatmaps(torch.rand(3, 8, 8), logh, torch.zeros(2, 2))


def test_plot_reliability_lines_follow_the_data():
    fig = plot_reliability([0.5, 0.9, 0.95], {"coupled": [0.7, 0.97, 1.0], "independent": [0.1, 0.2, 0.25]})
    ax = fig.axes[0]
    lines = {ln.get_label(): ln for ln in ax.lines}
    np.testing.assert_allclose(lines["coupled"].get_ydata(), [0.7, 0.97, 1.0])
    np.testing.assert_allclose(lines["calibrated"].get_ydata(), [0, 1])
    with pytest.raises(ValueError, match="levels"):
        plot_reliability([0.5, 1.0], {"a": [0.5, 1.0]})
    with pytest.raises(ValueError, match="coupled"):
        plot_reliability([0.5], {"coupled": [0.5, 0.6]})


def test_plot_mean_ll_colours_bars_below_uniform():
    fig = plot_mean_ll({"box": 5.0, "bowl": -3.0}, upper_bound=8.2)
    bars = fig.axes[0].patches
    heights = [b.get_height() for b in bars]
    assert heights == [5.0, -3.0]
    red = matplotlib.colors.to_rgba("tab:red")
    assert bars[1].get_facecolor() == red and bars[0].get_facecolor() != red
    grouped = plot_mean_ll({"coupled": {"box": 5.0, "can": 1.0}, "independent": {"box": -20.0}})
    assert len(grouped.axes[0].patches) == 4  # a NaN bar where a method lacks an object
    with pytest.raises(ValueError, match="per_object"):
        plot_mean_ll({})


def test_plot_recursion_sweep_draws_the_bound():
    fig = plot_recursion_sweep([2, 3, 4, 5], {"coupled": [3.0, 4.0, 4.5, 4.7]})
    lines = {ln.get_label(): ln for ln in fig.axes[0].lines}
    bound = lines["upper bound log(M/pi^2)"].get_ydata()
    np.testing.assert_allclose(bound, [math.log(72 * 8**s / math.pi**2) for s in (2, 3, 4, 5)])
    np.testing.assert_allclose(np.round(bound, 1), [6.1, 8.2, 10.3, 12.4])
    with pytest.raises(ValueError, match="mean_lls"):
        plot_recursion_sweep([2, 3], [1.0])


def test_plot_annotations_draws_every_instance():
    """One whole-object box, one visible box, one label and one keypoint set per instance."""
    from types import SimpleNamespace

    from kipode.viz import plot_annotations

    K = np.array([[200.0, 0.0, 79.5], [0.0, 200.0, 59.5], [0.0, 0.0, 1.0]])
    recs = [SimpleNamespace(obj_id=i, R=np.eye(3), t=np.array([0.02 * i, 0.0, 0.5]), K=K,
                            bbox_obj=[60, 40, 30, 30], bbox_visib=[62, 42, 20, 20], visib_fract=0.4)
            for i in (1, 2)]
    kp = {1: torch.zeros(4, 3, dtype=torch.float64), 2: torch.zeros(4, 3, dtype=torch.float64)}
    fig = plot_annotations(np.zeros((120, 160, 3), np.uint8), recs, kp, {1: "ape"})
    ax = fig.axes[0]
    assert len(ax.patches) == 4 and [t.get_text() for t in ax.texts] == ["ape 40%", "obj_2 40%"]
    assert len(ax.lines) == 2 and ax.lines[0].get_xdata()[0] == pytest.approx(79.5 + 200 * 0.02 / 0.5)
    with pytest.raises(ValueError, match="image"):
        plot_annotations(np.zeros((120, 160)), recs)
    plt.close(fig)


def _staged_record():
    """Two stages of 4 steps (the second on a new validation set), two points each, known values."""
    return {"n_keypoints": 16, "crop_size": 64,
            "stages": [{"stage": 1, "start_step": 0, "steps": 4, "entropy_floor": 45.4, "val_crops": 29,
                        "val_recursion": 2},
                       {"stage": 2, "start_step": 4, "steps": 4, "entropy_floor": 6.6, "val_crops": 25,
                        "val_recursion": 2}],
            "train": {"step": [2, 4, 6, 8], "hours": [0.1, 0.2, 0.3, 0.4], "stage": [1, 1, 2, 2],
                      "loss": [130.0, 80.0, 70.0, 60.0], "lr": [1e-3, 1e-4, 1e-3, 1e-4]},
            "val": {"step": [2, 4, 6, 8], "stage": [1, 1, 2, 2], "mean_ll": [0.0, 1.0, 2.0, 3.0],
                    "objects": {"box": [0.5, 1.5, None, 3.5]}}}


def test_plot_stage_history_draws_stages_floors_and_breaks():
    from kipode.viz import plot_stage_history

    fig = plot_stage_history(_staged_record())
    ax_loss, ax_val, ax_lr = fig.axes[:3]
    assert [ax.get_ylabel() for ax in (ax_loss, ax_val, ax_lr)] == [
        "loss, Eq. 7 (nats)", "validation meanLL (nats)", "learning rate"]
    lines = {ln.get_label(): ln for ln in ax_loss.lines}
    np.testing.assert_array_equal(lines["training loss"].get_xydata(),
                                  [[2, 130], [4, 80], [6, 70], [8, 60]])
    assert lines["uniform heatmaps 133.1"].get_ydata()[0] == pytest.approx(16 * math.log(64**2))
    floors = [ln.get_ydata().tolist() for ln in ax_loss.lines if ln.get_linestyle() == ":"]
    assert floors == [[45.4, 45.4], [6.6, 6.6]]  # each stage's own floor over its own steps
    # a stage boundary at step 4 in every panel, the stage numbers on top
    for ax in (ax_loss, ax_val, ax_lr):
        bounds = [ln.get_xdata()[0] for ln in ax.lines if ln.get_color() == "0.5"]  # the dashed grey lines
        assert bounds == [4]
    assert [t.get_text() for t in ax_loss.texts] == ["1", "2"]
    # the meanLL line is broken (a NaN) where the validation set changes; a missing object value is NaN too
    mean = {ln.get_label(): ln for ln in ax_val.lines}["all objects"].get_ydata()
    np.testing.assert_array_equal(np.isnan(mean), [False, False, True, False, False])
    box = {ln.get_label(): ln for ln in ax_val.lines}["box"].get_ydata()
    np.testing.assert_array_equal(np.isnan(box), [False, False, True, True, False])
    bound = {ln.get_label(): ln for ln in ax_val.lines}["bound, recursion 2: 6.15"].get_ydata()[0]
    assert bound == pytest.approx(math.log(72 * 64 / math.pi**2))
    assert ax_lr.get_yscale() == "log" and ax_lr.get_xlim() == (0.0, 8.0)


def test_plot_stage_history_draws_a_subset_of_stages():
    from kipode.viz import plot_stage_history

    fig = plot_stage_history(_staged_record(), stages=[2], title="stage 2")
    ax_loss, ax_val, ax_lr = fig.axes[:3]
    assert ax_lr.get_xlim() == (4.0, 8.0) and [t.get_text() for t in ax_loss.texts] == ["2"]
    loss = {ln.get_label(): ln for ln in ax_loss.lines}
    assert loss["training loss"].get_xdata().tolist() == [6, 8]
    assert not any(lbl.startswith("uniform") for lbl in loss)  # 70 nats is far from the uniform 133
    assert fig._suptitle.get_text() == "stage 2"
    with pytest.raises(ValueError, match="stages"):
        plot_stage_history(_staged_record(), stages=[3])
    with pytest.raises(ValueError, match="record"):
        plot_stage_history({"stages": [], "train": {}})


def _pose_row(r=20, n=4, seed=0, **extra):
    g = torch.Generator().manual_seed(seed)
    logh = torch.log_softmax(torch.randn(n, r * r, generator=g), -1).reshape(n, r, r)
    grid = healpix_grid(1)
    return {"image": torch.rand(3, r, r, generator=g), "log_heatmaps": logh, "rotations": grid,
            "probabilities": torch.rand(len(grid), generator=g), **extra}


def test_plot_pose_figure_composes_rows_of_crop_heatmaps_and_map():
    from kipode.viz import plot_pose_figure

    kp = torch.tensor([[3.0, 4.0], [10.0, 12.0], [15.0, 2.0], [1.0, 1.0]])
    rows = [_pose_row(keypoints_2d=kp, rotation_true=torch.eye(3), label="box", title="ln p = 1"),
            _pose_row(seed=1, label="clamp")]
    fig = plot_pose_figure(rows, channels=(0, 2))
    maps = [ax for ax in fig.axes if ax.name == "mollweide"]
    assert len(maps) == 2 and maps[0].get_title() == "ln p = 1"
    first = fig.axes[:3]  # the first row: crop, k_1, k_3
    assert [ax.get_title() for ax in first] == ["crop", r"$\log p(k_{1} \mid I)$", r"$\log p(k_{3} \mid I)$"]
    assert first[0].get_ylabel() == "box"
    # each heatmap is drawn in nats below its own peak, on the one shared scale of the colour bar
    shown = np.asarray(first[2].images[0].get_array())
    k3 = rows[0]["log_heatmaps"][2].double()
    np.testing.assert_allclose(shown, (k3 - k3.max()).numpy())
    assert first[2].images[0].norm.vmin == -12.0 and first[2].images[0].norm.vmax == 0.0
    # keypoint 3's cross on its heatmap and on the crop, at its pixel
    np.testing.assert_allclose(first[2].lines[0].get_xydata()[0], kp[2].numpy())
    assert len(first[0].lines) == 2
    assert all(len(ax.lines) == 0 for ax in fig.axes[4:6])  # no keypoints given for the second row


def test_plot_pose_figure_rejects_bad_rows():
    from kipode.viz import plot_pose_figure

    with pytest.raises(ValueError, match="rows"):
        plot_pose_figure([])
    with pytest.raises(ValueError, match="lacks"):
        plot_pose_figure([{"image": torch.rand(3, 8, 8)}])
    with pytest.raises(ValueError, match="channels"):
        plot_pose_figure([_pose_row(n=2)], channels=(0, 2))
    with pytest.raises(ValueError, match="differs"):
        plot_pose_figure([dict(_pose_row(), image=torch.rand(3, 9, 9))])
