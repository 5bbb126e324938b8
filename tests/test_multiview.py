"""Tests of kipode.multiview: several views fused into one distribution, and the next best view."""

from __future__ import annotations

import collections
import math

import numpy as np
import pytest
import torch

from kipode import so3
from kipode.approximations import Independent, Tau
from kipode.camera import project, transform_points
from kipode.distribution import LOG_UNIFORM, refined_rotation_distribution, rotation_distribution
from kipode.likelihood import pose_log_likelihood, translation_grid
from kipode.multiview import (
    View,
    camera_poses_from_object,
    choose_next_view,
    expected_information_gain,
    fused_log_likelihood,
    fused_position,
    fused_rotation_distribution,
    fused_translation_marginal,
    information_gains,
    pose_in_camera,
    pose_in_world,
    refined_fused_rotation_distribution,
    views_from_bop_poses,
    world_translation_grid,
)
from kipode.oracle import oracle_log_heatmaps, symmetric_oracle_log_heatmaps
from kipode.viewpoints import ViewpointWidths
from tests.helpers import (
    BATCH_SHAPES,
    GEN,
    K_CROP,
    T_OBJ,
    object_keypoints,
    one_thread,  # noqa: F401  (autouse fixture: one intra-op thread)
    pose_log_heatmaps,
    smooth_random_log_heatmaps,
)

F64 = torch.float64
EYE = torch.eye(3, dtype=F64)
ORIGIN = torch.zeros(3, dtype=F64)
SMALL = dict(recursion=2, translation_steps=3, translation_extent=0.002)  # 4608 x 9 poses: fast eager tests
HALF_TURN_Z = torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=F64))  # object-frame half turns: the twins
HALF_TURN_X = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=F64))


def orbit(deg: float, distance: float = 0.5) -> tuple[torch.Tensor, torch.Tensor]:
    """``(cam_R_world, cam_t_world)`` of a camera on the circle about the world's y axis through the origin
    and the object at ``T_OBJ``, looking at the object from ``distance``; 0 degrees is the world's camera."""
    a = math.radians(deg)
    centre = T_OBJ + distance * torch.tensor([math.sin(a), 0.0, -math.cos(a)], dtype=F64)
    forward = (T_OBJ - centre) / (T_OBJ - centre).norm()
    down = torch.tensor([0.0, 1.0, 0.0], dtype=F64)
    cam_R_world = torch.stack([torch.linalg.cross(down, forward), down, forward])  # rows: x, y, z axes
    return cam_R_world, -cam_R_world @ centre


def oracle_view(R_true, keypoints, camera, symmetries=None, sigma: float = 1.5) -> View:
    """The view from ``camera`` of the object at ``(R_true, T_OBJ)`` in the world, with ideal heatmaps that
    mix over ``symmetries`` (object frame, identity first; ``None``: one Gaussian per keypoint)."""
    cam_R_world, cam_t_world = camera
    R, t = cam_R_world @ R_true, cam_R_world @ T_OBJ + cam_t_world
    S = EYE[None] if symmetries is None else symmetries
    return View(symmetric_oracle_log_heatmaps(keypoints, R, t, K_CROP, S, 64, sigma), K_CROP, cam_R_world,
                cam_t_world)


def mass_near(d, R, cells: float = 2.0) -> float:
    """The mass of the cells within ``cells`` grid spacings of ``R``."""
    return float(d.mass[so3.geodesic_distance(d.grid, R) < cells * so3.grid_spacing(2)].sum())


@pytest.fixture(scope="module")
def scene():
    kp = object_keypoints()
    R0 = so3.random_rotations(1, generator=GEN(3), dtype=F64)[0]
    return kp, R0


# ------------------------------------------------------------------------------------- frames


@pytest.mark.parametrize("batch", BATCH_SHAPES)
def test_pose_in_camera_and_back_is_the_identity(batch):
    R_cam, t_cam = orbit(70.0)
    v = View(smooth_random_log_heatmaps(4, 16), K_CROP, R_cam, t_cam)
    n = int(np.prod(batch)) if batch else 1
    R = so3.random_rotations(n, generator=GEN(5), dtype=F64).reshape(*batch, 3, 3)
    t = torch.randn(*batch, 3, generator=GEN(6), dtype=F64)
    cam_R_obj, cam_t_obj = pose_in_camera(v, R, t)
    assert cam_R_obj.shape == (*batch, 3, 3) and cam_t_obj.shape == (*batch, 3)
    # matching letters: cam_R_obj = cam_R_world @ world_R_obj, a point of the object maps alike both ways
    point = torch.tensor([0.01, -0.02, 0.03], dtype=F64)
    in_world = R @ point + t
    torch.testing.assert_close(cam_R_obj @ point + cam_t_obj, in_world @ R_cam.T + t_cam)
    back_R, back_t = pose_in_world(v, cam_R_obj, cam_t_obj)
    torch.testing.assert_close(back_R, R)
    torch.testing.assert_close(back_t, t)


def test_the_camera_centre_lies_where_the_orbit_put_it():
    v = View(smooth_random_log_heatmaps(2, 8), K_CROP, *orbit(90.0))
    torch.testing.assert_close(v.camera_centre(), torch.tensor([0.5, 0.0, 0.5], dtype=F64))
    torch.testing.assert_close(pose_in_camera(v, EYE, T_OBJ)[1], torch.tensor([0.0, 0.0, 0.5], dtype=F64))


# ------------------------------------------------------------------------------------- one view


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("approx", ["coupled", "independent", Tau(4.0)])
def test_one_view_at_the_origin_is_the_single_view_distribution(scene, dtype, approx):
    kp, R0 = scene
    h = pose_log_heatmaps(R0, kp, sigma=1.5).to(dtype)
    single = rotation_distribution(h, kp, K_CROP, T_OBJ, approx=approx, **SMALL)
    fused = fused_rotation_distribution([View(h, K_CROP, EYE, ORIGIN)], kp, T_OBJ, approx=approx, **SMALL)
    assert fused.recursion == 2 and fused.log_density.dtype == dtype
    assert float((fused.log_density - single.log_density).abs().max()) <= 1e-6
    torch.testing.assert_close(fused.mass, single.mass, atol=1e-9, rtol=0)
    grid = world_translation_grid([View(h, K_CROP, EYE, ORIGIN)], T_OBJ, 3, 0.002)
    torch.testing.assert_close(grid, translation_grid(T_OBJ, 3, 0.002), atol=0, rtol=0)  # the very same grid


def test_one_view_anywhere_is_that_views_distribution_carried_into_the_world(scene):
    kp, R0 = scene
    camera = orbit(40.0)
    v = oracle_view(R0, kp, camera)
    fused = fused_rotation_distribution([v], kp, T_OBJ, **SMALL)
    # the same numbers, by the single-view likelihood at the poses the camera sees
    rotations = camera[0] @ fused.grid  # (M, 3, 3) cam_R_obj
    cam_t = translation_grid(camera[0] @ T_OBJ + camera[1], 3, 0.002)  # (9, 3) the camera's own grid
    table = pose_log_likelihood(v.log_heatmaps, kp, rotations[:, None], cam_t[None], K_CROP)  # (M, 9)
    expected = torch.log_softmax(torch.logsumexp(table, -1), 0) + math.log(len(fused)) + LOG_UNIFORM
    torch.testing.assert_close(fused.log_density, expected, atol=1e-9, rtol=0)
    assert float(so3.geodesic_distance(fused.mode(), R0)) < so3.grid_spacing(2)  # the world's truth


def test_coarse_to_fine_with_one_view_is_the_single_view_refinement(scene):
    kp, R0 = scene
    h = pose_log_heatmaps(R0, kp, sigma=1.5)
    kw = dict(recursion=2, coarse_recursion=1, keep=20, translation_steps=3, translation_extent=0.002)
    single = refined_rotation_distribution(h, kp, K_CROP, T_OBJ, **kw)
    fused = refined_fused_rotation_distribution([View(h, K_CROP, EYE, ORIGIN)], kp, T_OBJ, **kw)
    assert len(fused) == len(single) == 576 - 20 + 160
    assert torch.equal(fused.levels, single.levels) and torch.equal(fused.cells, single.cells)
    assert float((fused.log_density - single.log_density).abs().max()) <= 1e-6
    assert float(fused.mass.sum()) == pytest.approx(1.0, abs=1e-9)


# ------------------------------------------------------------------------------------- several views


def test_the_fused_log_likelihood_is_the_sum_of_the_views_at_their_poses(scene):
    kp, R0 = scene
    views = [oracle_view(R0, kp, orbit(0.0)), oracle_view(R0, kp, orbit(50.0), sigma=2.0),
             View(smooth_random_log_heatmaps(16, 64, seed=4), K_CROP, *orbit(-30.0), approx=Independent())]
    R = so3.random_rotations(7, generator=GEN(8), dtype=F64)
    t = T_OBJ + 0.002 * torch.randn(5, 3, generator=GEN(9), dtype=F64)
    fused = fused_log_likelihood(views, kp, R, t, approx="coupled")
    assert fused.shape == (7, 5)
    direct = torch.zeros(7, 5, dtype=F64)
    for v, approx in zip(views, ["coupled", "coupled", "independent"]):
        for i in range(7):
            for j in range(5):
                cam_R_obj = v.cam_R_world @ R[i]
                cam_t_obj = v.cam_R_world @ t[j] + v.cam_t_world
                direct[i, j] += pose_log_likelihood(v.log_heatmaps, kp, cam_R_obj, cam_t_obj, K_CROP, approx)
    torch.testing.assert_close(fused, direct, atol=1e-10, rtol=0)
    # batch shapes in front of the rotations and the translations
    assert fused_log_likelihood(views, kp, R[:6].reshape(2, 3, 3, 3), t[0], approx="coupled").shape == (2, 3)


def test_two_identical_views_are_one_view_with_doubled_terms(scene):
    kp, R0 = scene
    v = oracle_view(R0, kp, orbit(0.0))
    twice = fused_rotation_distribution([v, v], kp, T_OBJ, approx=Independent(), **SMALL)
    doubled = rotation_distribution(v.log_heatmaps, kp, K_CROP, T_OBJ, approx=Tau(0.5), **SMALL)  # 2 sum_i
    torch.testing.assert_close(twice.log_density, doubled.log_density, atol=1e-9, rtol=0)


def test_a_second_view_resolves_the_twin_of_a_symmetric_view(scene):
    """View 1 cannot tell R from its half-turned twin R Sz; view 2 (another camera) can: fused, no twin."""
    kp, R0 = scene
    ambiguous = oracle_view(R0, kp, orbit(0.0), torch.stack([EYE, HALF_TURN_Z]))
    clear = oracle_view(R0, kp, orbit(60.0))
    one = fused_rotation_distribution([ambiguous], kp, T_OBJ, **SMALL)
    other = fused_rotation_distribution([clear], kp, T_OBJ, **SMALL)
    both = fused_rotation_distribution([ambiguous, clear], kp, T_OBJ, **SMALL)
    true, twin = R0, R0 @ HALF_TURN_Z
    assert 0.3 < mass_near(one, true) < 0.45 and 0.3 < mass_near(one, twin) < 0.45  # measured 0.37, 0.38
    assert mass_near(both, true) > max(mass_near(one, true), mass_near(other, true))  # 0.99 > 0.95 > 0.37
    assert mass_near(both, twin) < 1e-3
    ll = [float(d.log_likelihood(true)) for d in (both, one, other)]
    assert ll[0] > max(ll[1:])


def test_two_views_with_different_twins_keep_only_the_truth(scene):
    """Each view alone is bimodal (a half turn about z, resp. x); the one pose both allow is the truth."""
    kp, R0 = scene
    v1 = oracle_view(R0, kp, orbit(0.0), torch.stack([EYE, HALF_TURN_Z]))
    v2 = oracle_view(R0, kp, orbit(60.0), torch.stack([EYE, HALF_TURN_X]))
    d1 = fused_rotation_distribution([v1], kp, T_OBJ, **SMALL)
    d2 = fused_rotation_distribution([v2], kp, T_OBJ, **SMALL)
    both = fused_rotation_distribution([v1, v2], kp, T_OBJ, **SMALL)
    assert mass_near(d1, R0 @ HALF_TURN_Z) > 0.3 and mass_near(d2, R0 @ HALF_TURN_X) > 0.3
    assert mass_near(both, R0) > 0.95  # measured 0.99; each alone 0.37 and 0.45
    assert mass_near(both, R0 @ HALF_TURN_Z) + mass_near(both, R0 @ HALF_TURN_X) < 1e-3


def test_the_translation_marginal_is_normalised_and_finds_the_true_offset(scene):
    kp, _ = scene
    R0 = so3.healpix_grid(1, dtype=F64)[123]  # the true pose on the grid: rotation and translation
    offset = torch.tensor([0.002, -0.001, 0.0], dtype=F64)  # on the 1 mm grid, in camera 1's image plane
    cam1 = orbit(0.0)
    cam_R_world, cam_t_world = orbit(45.0)
    h1 = pose_log_heatmaps(R0, kp, sigma=1.0, t=T_OBJ + offset)
    h2 = pose_log_heatmaps(cam_R_world @ R0, kp, sigma=1.0, t=cam_R_world @ (T_OBJ + offset) + cam_t_world)
    views = [View(h1, K_CROP, *cam1), View(h2, K_CROP, cam_R_world, cam_t_world)]
    for vs in (views[:1], views):
        world_t, log_mass = fused_translation_marginal(vs, kp, T_OBJ, recursion=1, translation_steps=5,
                                                       translation_extent=0.004)
        assert world_t.shape == (25, 3) and log_mass.shape == (25,)
        assert float(log_mass.exp().sum()) == pytest.approx(1.0, abs=1e-12)
        torch.testing.assert_close(world_t[int(log_mass.argmax())], T_OBJ + offset, atol=1e-12, rtol=0)


def test_the_world_grid_is_the_first_cameras_image_plane():
    camera = orbit(90.0)
    v = View(smooth_random_log_heatmaps(2, 8), K_CROP, *camera)
    grid = world_translation_grid([v], T_OBJ, 3, 0.002)  # camera at +x looking along -x: its plane is y-z
    torch.testing.assert_close(grid[:, 0], torch.full((9,), 0.0, dtype=F64), atol=1e-12, rtol=0)
    torch.testing.assert_close(grid.mean(0), T_OBJ, atol=1e-12, rtol=0)
    torch.testing.assert_close(pose_in_camera(v, EYE, grid)[1][:, 2], torch.full((9,), 0.5, dtype=F64))


def test_the_depth_grid_repeats_the_image_plane_along_the_first_cameras_axis():
    camera = orbit(90.0)
    v = View(smooth_random_log_heatmaps(2, 8), K_CROP, *camera)
    plane = world_translation_grid([v], T_OBJ, 3, 0.002)
    assert torch.equal(world_translation_grid([v], T_OBJ, 3, 0.002, depth_steps=1), plane)
    box = world_translation_grid([v], T_OBJ, 3, 0.002, depth_steps=5, depth_extent=0.008)
    assert box.shape == (45, 3)
    in_cam = pose_in_camera(v, EYE, box)[1].reshape(5, 9, 3)  # (D, T^2, 3) in the first camera
    depth = torch.tensor([-0.004, -0.002, 0.0, 0.002, 0.004], dtype=F64)
    torch.testing.assert_close(in_cam[..., 2], 0.5 + depth[:, None].expand(5, 9), atol=1e-12, rtol=0)
    for d in range(5):  # each depth is the image-plane grid moved along the optical axis
        torch.testing.assert_close(in_cam[d, :, :2], pose_in_camera(v, EYE, plane)[1][:, :2], atol=1e-12,
                                   rtol=0)
    cube = world_translation_grid([v], T_OBJ, 3, 0.002, depth_steps=3)  # default: as deep as it is wide
    assert sorted({round(float(z), 6) for z in pose_in_camera(v, EYE, cube)[1][:, 2]}) == [0.499, 0.5, 0.501]


def test_the_depth_grid_of_one_view_runs_the_separable_kernel_per_depth(scene):
    kp, R0 = scene
    camera = orbit(30.0)
    v = oracle_view(R0, kp, camera)
    kw = dict(recursion=1, translation_steps=3, translation_extent=0.002, depth_steps=3)
    fused = fused_rotation_distribution([v], kp, T_OBJ, **kw)
    world_t = world_translation_grid([v], T_OBJ, 3, 0.002, depth_steps=3)  # (27, 3)
    table = fused_log_likelihood([v], kp, fused.grid, world_t)  # (M, 27): the general path
    expected = torch.log_softmax(torch.logsumexp(table, -1), 0) + math.log(len(fused)) + LOG_UNIFORM
    torch.testing.assert_close(fused.log_density, expected, atol=1e-9, rtol=0)
    assert float(fused.mass.sum()) == pytest.approx(1.0, abs=1e-12)
    with pytest.raises(ValueError, match="depth_steps: must be a positive int"):
        fused_rotation_distribution([v], kp, T_OBJ, recursion=1, depth_steps=0)
    with pytest.raises(ValueError, match="depth_extent"):
        world_translation_grid([v], T_OBJ, 3, 0.002, depth_steps=3, depth_extent=-1.0)


def test_a_depth_grid_recovers_a_depth_error_that_a_second_view_sees(scene):
    kp, _ = scene
    R0 = so3.healpix_grid(1, dtype=F64)[77]  # on the grid, so the translation alone decides
    views = [oracle_view(R0, kp, c, sigma=1.0) for c in (orbit(0.0), orbit(90.0))]
    prior = T_OBJ + torch.tensor([0.0, 0.0, 0.004], dtype=F64)  # 4 mm too deep for camera 1
    kw = dict(recursion=1, translation_steps=5, translation_extent=0.004)
    flat_t, flat_mass = fused_translation_marginal(views, kp, prior, **kw)
    world_t, log_mass = fused_translation_marginal(views, kp, prior, depth_steps=5, depth_extent=0.008, **kw)
    assert world_t.shape == (125, 3) and float(log_mass.exp().sum()) == pytest.approx(1.0, abs=1e-12)
    torch.testing.assert_close(world_t[int(log_mass.argmax())], T_OBJ, atol=1e-9, rtol=0)
    assert float((flat_t[int(flat_mass.argmax())] - T_OBJ).norm()) >= 0.004  # no depth grid: stuck at 4 mm
    # the pose itself fits both views better once the depth may move: the evidence is far larger
    flat_ll = fused_log_likelihood(views, kp, R0, flat_t).max()
    deep_ll = fused_log_likelihood(views, kp, R0, world_t).max()
    assert float(deep_ll) > float(flat_ll) + 1.0


def test_the_fused_position_finds_the_object_that_the_views_see(scene):
    kp, R0 = scene
    views = [oracle_view(R0, kp, c, sigma=1.0) for c in (orbit(0.0), orbit(90.0))]
    prior = T_OBJ + torch.tensor([0.002, -0.001, 0.004], dtype=F64)  # 4 mm too deep for camera 1
    found = fused_position(views, kp, prior)
    assert found.shape == (3,) and found.dtype == F64
    assert float((found - T_OBJ).norm()) < 1e-3 < float((prior - T_OBJ).norm())
    # one view cannot tell its own depth: it moves the prior less along its axis than across it
    alone = fused_position(views[:1], kp, prior)
    assert abs(float(alone[0] - T_OBJ[0])) < 1e-3 and abs(float(alone[2] - T_OBJ[2])) > 1e-3


# ------------------------------------------------------------------------------------- real data


def test_views_from_bop_poses_put_world_at_camera_one():
    R = so3.random_rotations(3, generator=GEN(11), dtype=F64)
    t = torch.tensor([[0.0, 0.0, 0.6], [0.1, 0.0, 0.7], [0.0, -0.1, 0.5]], dtype=F64)
    h = [smooth_random_log_heatmaps(4, 16, seed=s) for s in range(3)]
    rounded = R + 1e-3 * torch.randn(3, 3, 3, generator=GEN(12), dtype=F64)  # real annotations are rounded
    views = views_from_bop_poses(h, [K_CROP] * 3, rounded, t)
    assert torch.equal(views[0].cam_R_world, EYE) and torch.equal(views[0].cam_t_world, ORIGIN)
    for k, v in enumerate(views):  # the reference object's world pose is its pose in camera 1
        cam_R_obj, cam_t_obj = pose_in_camera(v, so3.project_to_so3(rounded[0]), t[0])
        torch.testing.assert_close(cam_R_obj, so3.project_to_so3(rounded[k]))
        torch.testing.assert_close(cam_t_obj, t[k])
    with pytest.raises(ValueError, match="K: expected one per image"):
        views_from_bop_poses(h, [K_CROP] * 2, R, t)


def test_on_lmo_one_objects_motion_predicts_the_others():
    """LM-O's scene is static: the camera motion read from one object carries every other one (mostly)."""
    from kipode.data.bop import BopDataset, lmo_root

    root = lmo_root()
    if root is None:
        pytest.skip("no LM-O dataset here")
    by_image = collections.defaultdict(dict)
    for rec in BopDataset(root, split="test", max_occlusion=None):
        by_image[rec.im_id][rec.obj_id] = rec
    images = sorted(by_image)
    angles, shifts = [], []
    for a, b in zip(images[:-1], images[1:]):
        common = sorted(set(by_image[a]) & set(by_image[b]))
        ref = common[0]
        R = torch.tensor(np.stack([by_image[a][ref].R, by_image[b][ref].R]))
        t = torch.tensor(np.stack([by_image[a][ref].t, by_image[b][ref].t]))
        cam_R_world, cam_t_world = camera_poses_from_object(R, t)
        for o in common[1:]:
            R_pred = cam_R_world[1] @ torch.tensor(by_image[a][o].R)
            t_pred = cam_R_world[1] @ torch.tensor(by_image[a][o].t) + cam_t_world[1]
            angles.append(math.degrees(float(so3.geodesic_distance(R_pred, torch.tensor(by_image[b][o].R)))))
            shifts.append(float((t_pred - torch.tensor(by_image[b][o].t)).norm()))
    angles, shifts = np.array(angles), np.array(shifts)
    agree = (angles < 0.01) & (shifts < 1e-4)  # degrees, metres
    # measured: 77 % of 261 predictions agree (most to 1e-6 degrees and 1e-6 mm); the others are off by
    # 1 to 113 degrees or by millimetres (some frames' annotations of some objects are inconsistent with
    # the rest: choose the reference object with care, e.g. by consensus)
    assert len(angles) > 200 and agree.mean() > 0.7
    assert np.median(angles) < 1e-4 and np.median(shifts) < 1e-6


# ------------------------------------------------------------------------------------- the next best view


def _disc():
    """Eight keypoints on a nearly flat disc: seen face-on, its out-of-plane turns are poorly determined."""
    a = torch.tensor([0.0, 0.7, 1.9, 2.6, 3.5, 4.1, 5.0, 5.8], dtype=F64)
    return torch.stack([0.04 * torch.cos(a), 0.04 * torch.sin(a), 0.002 * torch.cos(3 * a)], -1)


def test_a_view_from_the_side_gains_more_than_the_same_view_again():
    kp = _disc()
    h = oracle_log_heatmaps(project(transform_points(EYE, T_OBJ, kp), K_CROP), 64, 1.5)
    belief = fused_rotation_distribution([View(h, K_CROP, EYE, ORIGIN)], kp, T_OBJ, **SMALL)
    candidates = [(K_CROP, *orbit(deg)) for deg in (0.0, 30.0, 60.0, 90.0)]
    gains = information_gains(belief, kp, candidates, T_OBJ, sigma_px=1.5, samples=32, generator=GEN(0))
    assert gains.shape == (4,) and bool((gains >= 0).all())
    assert float(gains[3]) > 2 * float(gains[0])  # measured 2.48 against 0.45 nats
    assert bool((gains[1:] > gains[:-1]).all())  # the further round, the more it adds: 0.45, 1.45, 2.21, 2.48
    assert choose_next_view(belief, kp, candidates, T_OBJ, sigma_px=1.5, samples=32, generator=GEN(0)) == 3
    one = expected_information_gain(belief, kp, *candidates[3], T_OBJ, sigma_px=1.5, samples=32,
                                    generator=GEN(0))
    assert float(one) == pytest.approx(float(gains[3]), abs=1e-12)  # the same draws: the same number
    # heatmaps far wider than the belief tell nothing
    blurred = information_gains(belief, kp, candidates, T_OBJ, sigma_px=50.0, samples=32, generator=GEN(0))
    assert bool((blurred >= 0).all()) and float(blurred.max()) < 0.01


AXES = torch.cat([EYE, -EYE])  # (6, 3): x, y, z, -x, -y, -z


def test_a_side_the_network_sees_badly_gains_less():
    """A ViewpointWidths of one width everywhere is that width; a side whose heatmaps are 50 px wide tells
    nothing, the other candidates keep their gains."""
    kp = _disc()
    h = oracle_log_heatmaps(project(transform_points(EYE, T_OBJ, kp), K_CROP), 64, 1.5)
    belief = fused_rotation_distribution([View(h, K_CROP, EYE, ORIGIN)], kp, T_OBJ, **SMALL)
    candidates = [(K_CROP, *orbit(deg)) for deg in (0.0, 90.0)]  # seen from -z (the first view) and +x
    kw = dict(samples=32)
    plain = information_gains(belief, kp, candidates, T_OBJ, sigma_px=1.5, generator=GEN(0), **kw)
    flat = ViewpointWidths(AXES, torch.full((6, len(kp)), 1.5, dtype=F64))
    same = information_gains(belief, kp, candidates, T_OBJ, sigma_px=flat, generator=GEN(0), **kw)
    torch.testing.assert_close(same, plain, atol=1e-9, rtol=0)
    side = ViewpointWidths(AXES, torch.tensor([50.0] + [1.5] * 5, dtype=F64)[:, None].expand(6, len(kp)),
                           kappa=30.0)  # from +x every heatmap is a blur
    seen = information_gains(belief, kp, candidates, T_OBJ, sigma_px=side, generator=GEN(0), **kw)
    assert float(seen[1]) < 0.05 < float(plain[1])
    assert float(seen[0]) == pytest.approx(float(plain[0]), abs=1e-3)
    with pytest.raises(ValueError, match="sigma_px: the ViewpointWidths has widths of 3 keypoints"):
        information_gains(belief, kp, candidates, T_OBJ, sigma_px=ViewpointWidths(AXES, torch.ones(6, 3)),
                          **kw)


def test_a_certain_belief_gains_nothing_and_an_ambiguous_one_about_log_2(scene):
    """Independent (Eq. 4) and sharp heatmaps: the posterior after a view is one cell, so the gain is the
    belief's entropy: 0 for a point mass, about log 2 for the twin pair."""
    kp, R0 = scene
    kw = dict(SMALL, approx="independent")
    certain = fused_rotation_distribution([oracle_view(R0, kp, orbit(0.0))], kp, T_OBJ, **kw)
    ambiguous = oracle_view(R0, kp, orbit(0.0), torch.stack([EYE, HALF_TURN_Z]))
    twins = fused_rotation_distribution([ambiguous], kp, T_OBJ, **kw)
    candidates = [(K_CROP, *orbit(0.0)), (K_CROP, *orbit(60.0))]
    g_certain = information_gains(certain, kp, candidates, T_OBJ, samples=16, approx="independent",
                                  generator=GEN(1))
    g_twins = information_gains(twins, kp, candidates, T_OBJ, samples=16, approx="independent",
                                generator=GEN(1))
    assert float(g_certain.max()) < 0.05  # measured 0.01
    torch.testing.assert_close(g_twins, torch.full((2,), math.log(2.0), dtype=F64), atol=0.05, rtol=0)


# ------------------------------------------------------------------------------------- bad input


def test_bad_inputs_name_the_argument(scene):
    kp, R0 = scene
    v = oracle_view(R0, kp, orbit(0.0))
    with pytest.raises(ValueError, match="views: empty"):
        fused_rotation_distribution([], kp, T_OBJ, **SMALL)
    with pytest.raises(ValueError, match=r"views\[1\]: expected a kipode.multiview.View"):
        fused_log_likelihood([v, v.log_heatmaps], kp, EYE, T_OBJ)
    with pytest.raises(ValueError, match=r"views\[1\].log_heatmaps: has 4 channels but keypoints has 16"):
        fused_log_likelihood([v, View(smooth_random_log_heatmaps(4, 64), K_CROP, EYE, ORIGIN)], kp, EYE,
                             T_OBJ)
    with pytest.raises(ValueError, match="cam_R_world: is not a rotation"):
        View(v.log_heatmaps, K_CROP, torch.diag(torch.tensor([1.0, 1.0, -1.0])), ORIGIN)  # a mirror
    with pytest.raises(ValueError, match="cam_R_world: is not a rotation"):
        View(v.log_heatmaps, K_CROP, 1.01 * EYE, ORIGIN)
    with pytest.raises(ValueError, match="cam_t_world"):
        View(v.log_heatmaps, K_CROP, EYE, torch.zeros(2))
    with pytest.raises(ValueError, match="K"):
        View(v.log_heatmaps, torch.eye(2), EYE, ORIGIN)
    with pytest.raises(ValueError, match="log_heatmaps"):
        View(torch.zeros(16, 8, 8), K_CROP, EYE, ORIGIN)  # not normalised
    with pytest.raises(ValueError, match="world_t_prior"):
        fused_rotation_distribution([v, v], kp, torch.zeros(2), **SMALL)
    with pytest.raises(ValueError, match="world_R_obj"):
        fused_log_likelihood([v], kp, torch.zeros(3, 4), T_OBJ)
    with pytest.raises(ValueError, match=r"views\[1\]: .*behind the camera"):
        behind = View(v.log_heatmaps, K_CROP, EYE, torch.tensor([0.0, 0.0, -1.0]))
        fused_log_likelihood([v, behind], kp, EYE, T_OBJ)
    with pytest.raises(ValueError, match="approx"):
        fused_rotation_distribution([v], kp, T_OBJ, approx="nonsense", **SMALL)
    with pytest.raises(ValueError, match="coarse_recursion: must be <= recursion"):
        refined_fused_rotation_distribution([v], kp, T_OBJ, recursion=1, coarse_recursion=2)
    belief = fused_rotation_distribution([v], kp, T_OBJ, **SMALL)
    with pytest.raises(ValueError, match="fused: expected a kipode.distribution.RotationDistribution"):
        information_gains("belief", kp, [(K_CROP, EYE, ORIGIN)], T_OBJ)
    with pytest.raises(ValueError, match="candidates: expected a non-empty sequence"):
        information_gains(belief, kp, [], T_OBJ)
    with pytest.raises(ValueError, match=r"candidates\[0\].cam_R_world: is not a rotation"):
        information_gains(belief, kp, [(K_CROP, 2 * EYE, ORIGIN)], T_OBJ)
    with pytest.raises(ValueError, match="candidate_cam_R_world, candidate_cam_t_world: the object is not"):
        expected_information_gain(belief, kp, K_CROP, EYE, torch.tensor([0.0, 0.0, -1.0]), T_OBJ)
    with pytest.raises(ValueError, match="samples: must be a positive int"):
        expected_information_gain(belief, kp, K_CROP, EYE, ORIGIN, T_OBJ, samples=0)
    with pytest.raises(ValueError, match="sigma"):
        expected_information_gain(belief, kp, K_CROP, EYE, ORIGIN, T_OBJ, sigma_px=0.0)
    with pytest.raises(ValueError, match="cam_t_obj"):
        camera_poses_from_object(so3.random_rotations(2, dtype=F64), torch.zeros(3, 3))
