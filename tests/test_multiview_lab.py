"""Tests of kipode.multiview_lab: pairs of views, the heatmaps' width, the next best view trial."""

from __future__ import annotations

import math

import pytest
import torch

from kipode import so3
from kipode.camera import project, transform_points
from kipode.data.crops import gaussian_log_heatmaps
from kipode.metrics import EvalCase
from kipode.multiview import ViewpointWidths
from kipode.multiview_eval import ViewGroup, fused_distribution_for
from kipode.multiview_lab import (
    camera_angle_deg,
    entropy_width_px,
    fit_viewpoint_widths,
    heatmap_width_px,
    keypoint_entropy_widths,
    next_view_trial,
    subgroup,
    view_pairs,
)
from kipode.oracle import oracle_log_heatmaps
from tests.helpers import GEN, K_CROP, T_OBJ, object_keypoints, one_thread  # noqa: F401

F64 = torch.float64


def orbit(deg: float) -> tuple[torch.Tensor, torch.Tensor]:
    """A camera 0.5 m from the object at ``T_OBJ``, turned ``deg`` about the world's y axis (0: the world)."""
    a = math.radians(deg)
    centre = T_OBJ + 0.5 * torch.tensor([math.sin(a), 0.0, -math.cos(a)], dtype=F64)
    forward = (T_OBJ - centre) / (T_OBJ - centre).norm()
    down = torch.tensor([0.0, 1.0, 0.0], dtype=F64)
    R = torch.stack([torch.linalg.cross(down, forward), down, forward])
    return R, -R @ centre


def oracle_group(degs=(0.0, 40.0, 80.0, 120.0), seed: int = 3, sigma: float = 1.5) -> ViewGroup:
    kp = object_keypoints()
    world_R = so3.random_rotations(1, generator=GEN(seed), dtype=F64)[0]
    cams = [orbit(d) for d in degs]
    cases = []
    for R_c, t_c in cams:
        R, t = R_c @ world_R, R_c @ T_OBJ + t_c
        h = oracle_log_heatmaps(project(transform_points(R, t, kp), K_CROP), 64, sigma)
        cases.append(EvalCase("obj", h.float(), kp, K_CROP, t, R, t))
    return ViewGroup("obj", 1, 0, tuple(range(len(degs))), tuple(cases), torch.stack([c[0] for c in cams]),
                     torch.stack([c[1] for c in cams]))


def test_heatmap_width_reads_a_gaussians_sigma():
    for sigma in (1.0, 2.5):
        h = gaussian_log_heatmaps(torch.tensor([[30.0, 31.0], [20.0, 40.0]]), 64, sigma)
        assert heatmap_width_px(h) == pytest.approx(sigma, abs=1e-3)
    two = torch.logsumexp(torch.stack([gaussian_log_heatmaps(torch.tensor([[20.0, 32.0]]), 64, 1.0),
                                       gaussian_log_heatmaps(torch.tensor([[44.0, 32.0]]), 64, 1.0)]), 0)
    assert heatmap_width_px(two - math.log(2)) > 5  # two peaks 24 px apart read wide
    with pytest.raises(ValueError, match="log_heatmaps"):
        heatmap_width_px(torch.zeros(4, 8))


def test_entropy_width_reads_a_gaussians_sigma_and_is_not_fooled_by_a_second_peak():
    pts = torch.tensor([[30.0, 31.0], [20.0, 40.0], [33.3, 25.6]])
    for sigma in (1.0, 2.5, 4.0):
        h = gaussian_log_heatmaps(pts, 64, sigma)
        assert entropy_width_px(h) == pytest.approx(sigma, rel=2e-3)  # the pixels' entropy is the density's
        assert entropy_width_px(torch.stack([h, h])) == pytest.approx(entropy_width_px(h))  # several views
    assert entropy_width_px(gaussian_log_heatmaps(pts, 64, 0.1)) == pytest.approx(
        1 / math.sqrt(2 * math.pi * math.e), rel=1e-3)  # one pixel: the floor
    two = torch.logsumexp(torch.stack([gaussian_log_heatmaps(torch.tensor([[20.0, 32.0]]), 64, 1.0),
                                       gaussian_log_heatmaps(torch.tensor([[44.0, 32.0]]), 64, 1.0)]), 0)
    two = two - math.log(2)  # two equal peaks 24 px apart: twice one peak's area, not a 12 px blur
    assert entropy_width_px(two) == pytest.approx(math.sqrt(2), rel=2e-3)
    assert heatmap_width_px(two) > 5
    with pytest.raises(ValueError, match="log_heatmaps"):
        entropy_width_px(torch.zeros(4, 8))


def test_the_angle_between_cameras_and_subgroups():
    g = oracle_group()
    assert camera_angle_deg(g, 0, 2) == pytest.approx(80.0, abs=1e-6)
    sub = subgroup(g, (0, 3))
    assert sub.n_views == 2 and sub.im_ids == (0, 3)
    assert camera_angle_deg(sub) == pytest.approx(120.0, abs=1e-6)
    torch.testing.assert_close(sub.R, g.R)
    with pytest.raises(ValueError, match="indices"):
        subgroup(g, (0, 0))
    with pytest.raises(ValueError, match="b: must be a view index"):
        camera_angle_deg(g, 0, 4)


def test_view_pairs_are_disjoint_and_half_a_sequence_apart():
    g = oracle_group((0.0, 20.0, 40.0, 60.0, 80.0))
    pairs = view_pairs([g])
    assert [p.im_ids for p in pairs] == [(0, 2), (1, 3)]
    assert [p.im_ids for p in view_pairs([g], pairs_per_group=1)] == [(0, 2)]
    with pytest.raises(ValueError, match=r"groups\[0\]: has 1 view"):
        view_pairs([subgroup(g, (0,))])


def test_next_view_trial_scores_every_candidate_as_the_fusion_would():
    g = oracle_group()
    kw = dict(recursion=1, translation_steps=3)
    trial = next_view_trial(g, samples=8, generator=GEN(0), **kw)
    assert trial.gains.shape == (3,) and trial.log_likelihoods.shape == (3,)
    assert bool((trial.gains >= 0).all())
    assert trial.chosen == int(torch.argmax(trial.gains))
    expected = fused_distribution_for(subgroup(g, (0, 2)), 2, 1, translation_steps=3).log_likelihood(g.R)
    assert float(trial.log_likelihoods[1]) == pytest.approx(float(expected), abs=1e-9)
    assert trial.first == pytest.approx(float(fused_distribution_for(g, 1, 1, translation_steps=3)
                                              .log_likelihood(g.R)), abs=1e-9)
    assert trial.hindsight >= trial.next_best and trial.hindsight >= trial.random
    assert trial.random == pytest.approx(float(trial.log_likelihoods.mean()))
    with pytest.raises(ValueError, match="group: has 1 view"):
        next_view_trial(subgroup(g, (0,)), **kw)
    with pytest.raises(ValueError, match="group: expected a kipode.multiview_eval.ViewGroup"):
        next_view_trial("g", **kw)


def test_viewpoint_widths_fitted_on_ideal_views_read_their_sigma_from_where_they_looked():
    g = oracle_group(sigma=1.5)
    fitted = fit_viewpoint_widths([g, oracle_group(seed=4, sigma=1.5)], kappa=6.0)
    assert set(fitted) == {"obj"}
    m = fitted["obj"]
    n = len(g.cases[0].keypoints)
    assert m.directions.shape == (8, 3) and m.widths.shape == (8, n) and m.kappa == 6.0
    torch.testing.assert_close(m.widths, torch.full_like(m.widths, 1.5), atol=2e-3, rtol=0)
    centre = -g.cam_R_world[1].T @ g.cam_t_world[1]  # view 1's camera, in the world
    world_R = g.cam_R_world[0].T @ g.cases[0].R.to(F64)
    torch.testing.assert_close(m.directions[1], world_R.T @ (centre - T_OBJ) / 0.5, atol=1e-6, rtol=0)
    h = g.cases[0].log_heatmaps
    assert keypoint_entropy_widths(h).shape == (h.shape[0],)
    assert entropy_width_px(h) == pytest.approx(float(keypoint_entropy_widths(h).median()))
    with pytest.raises(ValueError, match="groups: expected a non-empty"):
        fit_viewpoint_widths([])


def test_next_view_trial_takes_the_groups_viewpoint_widths():
    g = oracle_group(sigma=1.5)
    kw = dict(recursion=1, translation_steps=3, samples=8)
    n = len(g.cases[0].keypoints)
    flat = ViewpointWidths(torch.cat([torch.eye(3), -torch.eye(3)]), torch.full((6, n), 1.5))
    by_name = next_view_trial(g, sigma_px={"obj": flat}, generator=GEN(0), **kw)
    plain = next_view_trial(g, sigma_px=1.5, generator=GEN(0), **kw)
    torch.testing.assert_close(by_name.gains, plain.gains, atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="sigma_px: has widths of \\['cup'\\], not of the group's object"):
        next_view_trial(g, sigma_px={"cup": flat}, **kw)
