import logging
import re

import ipywidgets as W
import pytest
import torch

from kipode.camera import project, transform_points
from kipode.evaluate import upper_bound
from kipode.so3 import random_rotations
from kipode.widgets import PoseExplorer, offset_rotation

R_CROP = 48
K_CROP = torch.tensor([[300.0, 0.0, 23.5], [0.0, 300.0, 23.5], [0.0, 0.0, 1.0]], dtype=torch.float64)


def _items(n_per_object=2, obj_ids=(1, 2), seed=0):
    """Crop items like CropDataset's, made without rendering: random images, known poses."""
    g = torch.Generator().manual_seed(seed)
    kps = {o: (torch.rand(8, 3, generator=g, dtype=torch.float64) - 0.5) * 0.06 for o in obj_ids}
    items = []
    for o in obj_ids:
        for R in random_rotations(n_per_object, generator=g, dtype=torch.float64):
            t = torch.tensor([0.0, 0.0, 0.5], dtype=torch.float64)
            kp2d = project(transform_points(R, t, kps[o]), K_CROP)
            items.append({"image": torch.rand(3, R_CROP, R_CROP, generator=g), "K": K_CROP, "R": R, "t": t,
                          "t_est": t + 0.002, "obj_id": o, "keypoints_2d": kp2d})
    return items, kps


@pytest.fixture
def explorer():
    items, kps = _items()
    return PoseExplorer(records=items, keypoints=kps, recursion=1, channels=(0, 1), translation_steps=3)


def _number(ex) -> float:
    m = re.search(r"log-likelihood.*?<b>(-?\d+\.\d{3})</b>", ex.loglik_label.value)
    assert m, ex.loglik_label.value
    return float(m.group(1))


def test_explorer_contract_widgets_and_classes(explorer):
    ex = explorer
    assert isinstance(ex.widget, W.VBox) and "kipode-explorer" in ex.widget._dom_classes
    contract = [("rx", "kipode-rx", W.FloatSlider), ("ry", "kipode-ry", W.FloatSlider),
                ("rz", "kipode-rz", W.FloatSlider), ("approx_toggle", "kipode-approx", W.ToggleButtons),
                ("loglik_label", "kipode-loglik", W.HTML), ("heatmap_image", "kipode-heatmaps", W.Image),
                ("mollweide_image", "kipode-mollweide", W.Image), ("error_html", "kipode-error", W.HTML)]
    for name, cls, kind in contract:
        w = getattr(ex, name)
        assert isinstance(w, kind) and cls in w._dom_classes, name
    assert isinstance(ex.object_dropdown, W.Dropdown) and isinstance(ex.image_slider, W.IntSlider)
    assert isinstance(ex.tau_slider, W.FloatSlider)
    assert (ex.recursion_slider.min, ex.recursion_slider.max) == (1, 4)
    assert tuple(ex.approx_toggle.options) == ("coupled", "independent", "tau")
    for img in (ex.heatmap_image, ex.mollweide_image):
        assert bytes(img.value[:8]) == b"\x89PNG\r\n\x1a\n" and len(img.value) > 2000
    assert ex.error_html.value == ""
    assert "log-likelihood" in ex.loglik_label.value and "k7:" in ex.loglik_label.value


def test_turning_the_pose_changes_the_likelihood(explorer):
    ex = explorer
    at_truth = _number(ex)
    png = bytes(ex.heatmap_image.value)
    ex.rx.value = 25.0
    assert ex.error_html.value == ""
    turned = _number(ex)
    # oracle heatmaps peak at the true keypoints: turning away lowers the likelihood
    assert turned < at_truth - 0.5
    torch.testing.assert_close(ex.state["R"], offset_rotation(25, 0, 0) @ ex.items[ex.index]["R"])
    assert bytes(ex.heatmap_image.value) != png
    assert ex.state["log_density"] <= ex.state["log_density_true"] + 1e-9
    ex.reset_pose()
    assert ex.rx.value == 0 and abs(_number(ex) - at_truth) < 1e-3


def test_switching_the_approximation(explorer):
    ex = explorer
    ex.ry.value = 10.0
    coupled = ex.state["log_likelihood"]
    ex.approx_toggle.value = "independent"
    independent = ex.state["log_likelihood"]
    n = ex.state["per_keypoint"].numel()
    # Eq. 6 is Eq. 4 divided by N (the N-th root of the product)
    assert abs(independent - n * coupled) < 1e-6 * max(1.0, abs(independent))
    assert _number(ex) == pytest.approx(independent, abs=1e-3)
    assert ex.tau_slider.disabled
    ex.approx_toggle.value = "tau"
    assert not ex.tau_slider.disabled
    ex.tau_slider.value = 2.0
    assert ex.state["approx"] == 2.0
    assert ex.state["log_likelihood"] == pytest.approx(independent / 2.0, rel=1e-6)
    assert ex.error_html.value == ""


def test_object_image_and_recursion_controls(explorer):
    ex = explorer
    ex.image_slider.value = 1
    assert ex.state["index"] == 1
    ex.object_dropdown.value = 2
    assert ex.state["obj_id"] == 2 and ex.image_slider.value == 0 and ex.state["index"] == 2
    ex.recursion_slider.value = 2
    assert ex.state["recursion"] == 2
    assert f"upper bound {upper_bound(2):.3f}" in ex.loglik_label.value
    # cached: going back to recursion 1 reuses the distribution
    n_cached = len(ex._dists)
    ex.recursion_slider.value = 1
    assert len(ex._dists) == n_cached
    assert ex.error_html.value == ""


def test_errors_land_in_the_error_area(explorer, caplog):
    ex = explorer
    before = ex.loglik_label.value

    def broken(index):
        raise RuntimeError("heatmaps exploded")

    ex._log_heatmaps = broken
    with caplog.at_level(logging.ERROR, logger="kipode.widgets"):
        ex.rz.value = 15.0  # must not raise
    assert "heatmaps exploded" in ex.error_html.value and "RuntimeError" in ex.error_html.value
    assert "kipode-error" in ex.error_html._dom_classes
    assert any("update failed" in r.getMessage() for r in caplog.records)
    assert ex.loglik_label.value == before
    del ex._log_heatmaps  # the class's method again
    ex.rz.value = 5.0
    assert ex.error_html.value == ""


def test_bad_arguments():
    items, kps = _items(1, obj_ids=(1,))
    with pytest.raises(ValueError, match="recursion"):
        PoseExplorer(records=items, keypoints=kps, recursion=5)
    with pytest.raises(ValueError, match="keypoints"):
        PoseExplorer(records=items, keypoints={7: kps[1]})
    with pytest.raises(ValueError, match="records"):
        PoseExplorer(records=[], keypoints=kps)


def test_explorer_crops_bop_records(tmp_path):
    """BOP records are cropped with the evaluation protocol; keypoints default to the objects' own."""
    from kipode.data.bop import BopDataset
    from kipode.data.synthetic import write_dataset
    from kipode.objects import make_object

    write_dataset(tmp_path, [make_object("clamp")], split="test", n_images=2, width=160, height=120,
                  K=[[266.7, 0, 79.5], [0, 266.9, 59.5], [0, 0, 1]], size_px=(50.0, 70.0),
                  objects_per_image=(1, 1), progress=False, seed=2)
    ex = PoseExplorer(records=BopDataset(tmp_path, split="test"), recursion=1, translation_steps=3)
    assert [o for _, o in ex.object_dropdown.options] == [2] and ex.image_slider.max == 1
    assert ex.state["object"] == "clamp" and ex.error_html.value == ""
    item = ex.items[0]
    assert item["image"].shape == (3, 64, 64)
    # the oracle heatmaps peak at the true keypoints: the truth's per-keypoint values are near the top
    peak = ex._log_heatmaps(0).flatten(1).max(-1).values
    assert bool((ex.state["per_keypoint"] > peak.double() - 1.0).all())
