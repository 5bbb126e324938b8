import logging
import math
import re

import ipywidgets as W
import pytest
import torch

from kipode.approximations import Coupled, parse_approximation
from kipode.camera import project, transform_points
from kipode.distribution import LOG_UNIFORM, log_density_bound
from kipode.likelihood import pose_log_likelihood
from kipode.so3 import random_rotations
from kipode.widgets import CACHE_SIZE, ExplorerResult, ExplorerSession, PoseExplorer, offset_rotation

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
    # keypoints are named k_1 ... k_N: the last of the 8 is k_8
    assert "log-likelihood" in ex.loglik_label.value and "k<sub>8</sub>:" in ex.loglik_label.value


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
    assert f"upper bound {log_density_bound(2):.3f}" in ex.loglik_label.value
    # cached: going back to recursion 1 reuses the distribution
    n_cached = len(ex.session.distribution_cache)
    ex.recursion_slider.value = 1
    assert len(ex.session.distribution_cache) == n_cached
    assert ex.error_html.value == ""


def test_errors_land_in_the_error_area(explorer, caplog):
    ex = explorer
    before = ex.loglik_label.value

    def broken(index):
        raise RuntimeError("heatmaps exploded")

    ex.session.log_heatmaps = broken
    with caplog.at_level(logging.ERROR, logger="kipode.widgets"):
        ex.rz.value = 15.0  # must not raise
    assert "heatmaps exploded" in ex.error_html.value and "RuntimeError" in ex.error_html.value
    assert "kipode-error" in ex.error_html._dom_classes
    assert any("update failed" in r.getMessage() for r in caplog.records)
    assert ex.loglik_label.value == before
    del ex.session.log_heatmaps  # the class's method again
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
    peak = ex.session.log_heatmaps(0).flatten(1).max(-1).values
    assert bool((ex.state["per_keypoint"] > peak.double() - 1.0).all())


# ---------------------------------------------------------------------- the session, without widgets


@pytest.fixture
def session():
    items, kps = _items()
    return ExplorerSession(records=items, keypoints=kps, channels=(0, 1), translation_steps=3)


def _old_offset_rotation(rx, ry, rz):
    """The explorer's former hand-written formula: ``Rz(rz) @ Ry(ry) @ Rx(rx)``, degrees."""
    a, b, c = (math.radians(v) for v in (rx, ry, rz))
    Rx = torch.tensor([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]],
                      dtype=torch.float64)
    Ry = torch.tensor([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]],
                      dtype=torch.float64)
    Rz = torch.tensor([[math.cos(c), -math.sin(c), 0], [math.sin(c), math.cos(c), 0], [0, 0, 1]],
                      dtype=torch.float64)
    return Rz @ Ry @ Rx


@pytest.mark.parametrize("angles", [(0, 0, 0), (25, 0, 0), (0, -40, 0), (0, 0, 90), (25, -40, 170),
                                    (-180, 33.3, 12), (179, 89, -91)])
def test_offset_rotation_matches_the_former_formula(angles):
    torch.testing.assert_close(offset_rotation(*angles), _old_offset_rotation(*angles), atol=1e-12, rtol=0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_offset_rotation_dtype(dtype):
    R = offset_rotation(10, 20, 30, dtype=dtype)
    assert R.shape == (3, 3) and R.dtype == dtype
    torch.testing.assert_close(R @ R.T, torch.eye(3, dtype=dtype), atol=1e-6, rtol=0)


def test_session_needs_no_widgets(session, monkeypatch):
    """Everything the view shows comes from the session without a widget being made."""
    made = []
    monkeypatch.setattr(W.Widget, "__init__", lambda *a, **k: made.append(a) or pytest.fail("widget made"))
    r = session.evaluate(0, "coupled", 1, rx=10.0)
    assert isinstance(r, ExplorerResult)
    for png in (session.heatmap_png(0, r.R), session.mollweide_png(0, "coupled", 1, r.R)):
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 2000
    assert not made


def test_session_data(session):
    assert session.object_ids == (1, 2)
    assert session.indices(1) == [0, 1] and session.indices(2) == [2, 3]
    assert session.object_name(1) == "box" and session.object_name(9) == "obj_000009"
    assert session.max_keypoints == 8
    h = session.log_heatmaps(3)
    assert h.shape == (8, R_CROP, R_CROP) and h.dtype == torch.float32
    assert session.log_heatmaps(3) is h  # cached per item
    torch.testing.assert_close(h.exp().sum((-2, -1)), torch.ones(8), atol=1e-4, rtol=0)
    with pytest.raises(ValueError, match="obj_id"):
        session.indices(7)


def test_session_cache_is_bounded_and_returns_the_same_object(session):
    cache = session.distribution_cache
    assert cache.maxsize == CACHE_SIZE == 4
    first = session.distribution(0, "coupled", 1)
    assert session.distribution(0, "coupled", 1) is first
    assert session.distribution(0, "tau=8", 1) is session.distribution(0, 8.0, 1)  # one key per approximation
    queries = [(i, a, 1) for i in range(4) for a in ("coupled", "independent")]
    for q in queries:
        session.distribution(*q)
        assert len(cache) <= CACHE_SIZE
    assert len(cache) == CACHE_SIZE
    assert cache.keys() == [(i, parse_approximation(a), s) for i, a, s in queries[-CACHE_SIZE:]]  # LRU first
    assert (0, Coupled(), 1) not in cache  # dropped, so made again
    assert session.distribution(0, "coupled", 1) is not first
    last = session.distribution(*queries[-1])
    session.distribution(*queries[-2])  # a hit refreshes its key ...
    assert cache.keys()[-1] == (queries[-2][0], parse_approximation(queries[-2][1]), queries[-2][2])
    assert session.distribution(*queries[-1]) is last
    for q in [(i, 2.0, 1) for i in range(4)]:  # ... and the Mollweide figures are bounded alike
        session.mollweide_png(*q, session.pose(q[0]))
    assert len(session._mollweide_figures) == CACHE_SIZE and len(cache) == CACHE_SIZE


def test_session_cache_size():
    items, kps = _items(1, obj_ids=(1,))
    s = ExplorerSession(records=items, keypoints=kps, translation_steps=3, cache_size=1)
    d = s.distribution(0, "coupled", 1)
    s.distribution(0, "independent", 1)
    assert len(s.distribution_cache) == 1 and s.distribution(0, "coupled", 1) is not d
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match="cache_size"):
            ExplorerSession(records=items, keypoints=kps, cache_size=bad)


@pytest.mark.parametrize(("approx", "recursion"),
                         [("coupled", 1), ("coupled", 2), (4.0, 1), ("independent", 2)])
def test_oracle_distribution_at_the_truth_beats_uniform(session, approx, recursion):
    # Eq. 4 is overconfident: at recursion 1 its peak cell can miss the truth's (not tested there)
    for index in range(len(session.items)):
        dist = session.distribution(index, approx, recursion)
        ll = float(dist.log_likelihood(torch.as_tensor(session.items[index]["R"], dtype=torch.float64)))
        assert LOG_UNIFORM + 1.0 < ll <= log_density_bound(recursion) + 1e-4


def test_zero_offset_is_the_true_pose(session):
    item = session.items[1]
    r = session.evaluate(1, "coupled", 1)
    assert torch.equal(r.R, torch.as_tensor(item["R"], dtype=torch.float64))
    assert r.log_density == r.log_density_true
    logh, kp = session.log_heatmaps(1), session.keypoints[item["obj_id"]]
    expected = pose_log_likelihood(logh, kp, item["R"].double(), item["t"].double(), item["K"].double())
    assert r.log_likelihood == pytest.approx(float(expected), abs=1e-9)
    assert (r.index, r.obj_id, r.object, r.approx, r.approx_label, r.recursion) == (1, 1, "box", Coupled(),
                                                                                     "coupled", 1)
    assert r.per_keypoint.shape == (8,)
    assert r.log_uniform == LOG_UNIFORM and r.log_density_bound == log_density_bound(1)
    turned = session.evaluate(1, "coupled", 1, rx=30.0)
    torch.testing.assert_close(turned.R, offset_rotation(30, 0, 0) @ r.R)
    assert turned.log_likelihood < r.log_likelihood and turned.log_density_true == r.log_density_true


def test_session_matches_the_view(explorer):
    ex = explorer
    ex.rx.value, ex.approx_toggle.value = 12.0, "independent"
    r = ex.session.evaluate(ex.index, "independent", 1, rx=12.0)
    assert (ex.result.log_likelihood, ex.result.log_density) == (r.log_likelihood, r.log_density)
    torch.testing.assert_close(ex.result.R, r.R, atol=0, rtol=0)
    assert ex.state["log_likelihood"] == r.log_likelihood
    assert ex.state["log_density_true"] == r.log_density_true
    assert ex.items is ex.session.items and ex.keypoints is ex.session.keypoints
    view = PoseExplorer.from_session(ex.session, recursion=1)
    assert view.session is ex.session and view.state["index"] == 0 and view.error_html.value == ""
    with pytest.raises(AttributeError, match="no_such_thing"):
        ex.no_such_thing  # noqa: B018


def test_session_bad_arguments(session):
    n = len(session.items)
    for bad in (-1, n, 1.0, "0", True, None):
        with pytest.raises(ValueError, match=f"index: .*0..{n - 1}"):
            session.evaluate(bad, "coupled", 1)
        with pytest.raises(ValueError, match="index"):
            session.log_heatmaps(bad)
    for bad in ("cuopled", -1.0, 0, float("nan"), True):
        with pytest.raises(ValueError, match="approx"):
            session.distribution(0, bad, 1)
        with pytest.raises(ValueError, match="approx"):
            session.evaluate(0, bad, 1)
    for bad in (0, 5, 2.0, "2", True):
        with pytest.raises(ValueError, match="recursion: .*1 to 4"):
            session.distribution(0, "coupled", bad)
    for name in ("rx", "ry", "rz"):
        for bad in (float("nan"), float("inf"), "ten", None):
            with pytest.raises(ValueError, match=name):
                session.evaluate(0, "coupled", 1, **{name: bad})
    with pytest.raises(ValueError, match="records"):
        ExplorerSession(records=[], keypoints={})
    assert len(session.distribution_cache) == 0  # nothing was computed for a bad query


def test_session_default_records_are_the_synthetic_test_set(tmp_path, monkeypatch):
    """``records=None`` crops ``synthetic_test_set(seed, images_per_object)`` (a small set here)."""
    import kipode.widgets
    from kipode.data.synthetic import write_dataset
    from kipode.objects import make_object

    write_dataset(tmp_path, [make_object("box")], split="test", n_images=1, width=160, height=120,
                  K=[[266.7, 0, 79.5], [0, 266.9, 59.5], [0, 0, 1]], size_px=(50.0, 70.0),
                  objects_per_image=(1, 1), progress=False, seed=3)
    calls = []

    def fake(seed, images_per_object, **kwargs):
        calls.append((seed, images_per_object))
        return tmp_path

    monkeypatch.setattr(kipode.widgets, "synthetic_test_set", fake)  # the name the explorer imported
    s = ExplorerSession(seed=5, images_per_object=2, translation_steps=3)
    assert calls == [(5, 2)] and s.object_ids == (1,) and s.items[0]["image"].shape == (3, 64, 64)


def test_from_checkpoint_loads_a_ki_pode_method_and_refuses_ipdf(tmp_path):
    """The explorer loads models through the method protocol: a Ki-Pode checkpoint gives its network,
    keypoints and names; an IPDF one, whose density is its own, is refused with its name."""
    from kipode.baselines.ipdf import IPDF
    from kipode.checkpoint import model_metadata, save_checkpoint
    from kipode.model import KeypointUNet

    items, kps = _items()
    items = [{**it, "image": torch.rand(3, 64, 64)} for it in items]  # the network's crops: a multiple of 32
    torch.manual_seed(0)
    net = KeypointUNet([1, 2], 8, width=0.125)
    meta = model_metadata(net, {1: kps[1], 2: kps[2]}, crop_size=64, names={1: "a", 2: "b"})
    path = save_checkpoint(tmp_path / "k.pt", net, meta)
    ex = PoseExplorer.from_checkpoint(path, records=items, recursion=1, channels=(0, 1), translation_steps=3)
    assert ex.session.model is not None and ex.state["object"] == "a" and ex.error_html.value == ""
    torch.testing.assert_close(ex.session.keypoints[2], kps[2])
    ipdf = IPDF([1, 2], width=0.125, hidden=16, layers=2, frequencies=2)
    bad = save_checkpoint(tmp_path / "i.pt", ipdf, model_metadata(ipdf, None, crop_size=64))
    with pytest.raises(ValueError, match="is a ipdf network, whose density is its own"):
        ExplorerSession.from_checkpoint(bad, records=items)
