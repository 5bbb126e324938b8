"""Tests of kipode.oracle: the ideal network's heatmaps, plain and symmetric."""

import math

import pytest
import torch

from kipode import ShapeError
from kipode.data.crops import gaussian_heatmaps
from kipode.oracle import oracle_log_heatmaps, symmetric_oracle_log_heatmaps, symmetry_mixtures
from tests.helpers import BATCH_SHAPES, FLOAT_DTYPES


@pytest.mark.parametrize("batch", BATCH_SHAPES)
@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_oracle_heatmaps_are_normalised_gaussians(batch, dtype):
    g = torch.Generator().manual_seed(1)
    kp = torch.rand(*batch, 4, 2, generator=g, dtype=dtype) * 6 + 5
    h = oracle_log_heatmaps(kp, size=16, sigma=1.5)
    assert h.shape == (*batch, 4, 16, 16) and h.dtype == dtype
    assert torch.isfinite(h).all()
    torch.testing.assert_close(h.exp().sum((-1, -2)), torch.ones(*batch, 4, dtype=dtype))
    # the mean of the heatmap is the keypoint (it lies well inside the crop)
    p = h.exp()
    px = torch.arange(16, dtype=dtype)
    u = (p.sum(-2) * px).sum(-1)
    v = (p.sum(-1) * px).sum(-1)
    torch.testing.assert_close(torch.stack([u, v], -1), kp, atol=0.02, rtol=0)
    # log-ratio between two pixels is the Gaussian's exponent
    k0 = kp.reshape(-1, 4, 2)[0, 0]
    d0 = (0 - k0[0]) ** 2 + (0 - k0[1]) ** 2
    d1 = (5 - k0[0]) ** 2 + (3 - k0[1]) ** 2
    hf = h.reshape(-1, 4, 16, 16)[0, 0]
    assert math.isclose(float(hf[3, 5] - hf[0, 0]), float((d0 - d1) / (2 * 1.5**2)), rel_tol=1e-4)


def test_oracle_heatmaps_reject_bad_input():
    with pytest.raises(ShapeError, match="keypoints_2d"):
        oracle_log_heatmaps(torch.zeros(4, 3), size=8)
    with pytest.raises(ValueError, match="size"):
        oracle_log_heatmaps(torch.zeros(4, 2), size=0)
    with pytest.raises(ValueError, match="sigma"):
        oracle_log_heatmaps(torch.zeros(4, 2), size=8, sigma=0.0)
    with pytest.raises(ValueError, match="finite"):
        oracle_log_heatmaps(torch.full((4, 2), float("nan")), size=8)


_K_SYM = torch.tensor([[200.0, 0, 31.5], [0, 200.0, 31.5], [0, 0, 1]], dtype=torch.float64)


def _turns_about_z(n):
    from kipode.so3 import rotvec_to_rotmat

    phi = torch.arange(n, dtype=torch.float64) * (2 * math.pi / n)
    return rotvec_to_rotmat(torch.stack([0 * phi, 0 * phi, phi], -1))  # (n, 3, 3), identity first


def test_symmetric_oracle_with_the_identity_is_the_plain_oracle():
    from kipode.camera import project, transform_points
    from kipode.so3 import random_rotations

    g = torch.Generator().manual_seed(3)
    kp = (torch.rand(5, 3, generator=g, dtype=torch.float64) - 0.5) * 0.05
    R = random_rotations(1, generator=g, dtype=torch.float64)[0]
    t = torch.tensor([0.0, 0.0, 0.5], dtype=torch.float64)
    identity = torch.eye(3, dtype=torch.float64)[None]
    h = symmetric_oracle_log_heatmaps(kp, R, t, _K_SYM, identity, size=64, sigma=1.5)
    plain = oracle_log_heatmaps(project(transform_points(R, t, kp), _K_SYM), 64, 1.5)
    torch.testing.assert_close(h, plain)
    # a keypoint on the symmetry axis is fixed by every turn: its heatmap stays one Gaussian, for an
    # axis through any point c (here c = kp[0], axis parallel to z)
    h_turns = symmetric_oracle_log_heatmaps(kp, R, t, _K_SYM, _turns_about_z(8), size=64, sigma=1.5,
                                            centre=kp[0])
    torch.testing.assert_close(h_turns[0], plain[0])
    assert not torch.allclose(h_turns[1], plain[1])


def test_symmetric_oracle_splits_a_half_turn_into_two_peaks_and_a_turn_into_a_ring():
    t = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    kp = torch.tensor([[0.05, 0.0, 0.0]], dtype=torch.float64)  # 10 px right of the axis at this depth
    eye = torch.eye(3, dtype=torch.float64)
    h2 = symmetric_oracle_log_heatmaps(kp, eye, t, _K_SYM, _turns_about_z(2), size=64, sigma=1.0)[0].exp()
    torch.testing.assert_close(h2.sum(), torch.tensor(1.0, dtype=torch.float64))
    left, right = h2[:, :32].sum(), h2[:, 32:].sum()  # peaks at u = 41.5 and u = 21.5
    assert abs(float(left) - 0.5) < 1e-6 and abs(float(right) - 0.5) < 1e-6
    # the camera looks down the axis, so the turns trace a circle of 10 px around the crop's centre
    ring = symmetric_oracle_log_heatmaps(kp, eye, t, _K_SYM, _turns_about_z(180), size=64, sigma=1.0)[0].exp()
    px = torch.arange(64, dtype=torch.float64) - 31.5
    radius = (px[:, None] ** 2 + px[None, :] ** 2).sqrt()  # [v, u]
    mean_radius = float((ring * radius).sum())
    assert abs(mean_radius - 10.0) < 0.1
    quadrants = [float(ring[:32, :32].sum()), float(ring[:32, 32:].sum()), float(ring[32:, :32].sum()),
                 float(ring[32:, 32:].sum())]
    assert max(abs(q - 0.25) for q in quadrants) < 1e-3


def test_symmetric_oracle_rejects_bad_input():
    eye, t = torch.eye(3), torch.tensor([0.0, 0.0, 1.0])
    kp = torch.tensor([[0.01, 0.0, 0.0]])
    with pytest.raises(ValueError, match="symmetries: empty"):
        symmetric_oracle_log_heatmaps(kp, eye, t, _K_SYM, torch.zeros(0, 3, 3), size=16)
    with pytest.raises(ShapeError, match="keypoints"):
        symmetric_oracle_log_heatmaps(kp[:, :2], eye, t, _K_SYM, eye[None], size=16)
    with pytest.raises(ShapeError, match="centre"):
        symmetric_oracle_log_heatmaps(kp, eye, t, _K_SYM, eye[None], size=16, centre=torch.zeros(2))
    with pytest.raises(ValueError, match="sigma"):
        symmetric_oracle_log_heatmaps(kp, eye, t, _K_SYM, eye[None], size=16, sigma=-1.0)


def test_oracle_is_the_log_of_the_training_target():
    """One Gaussian heatmap in kipode: the oracle's exponential is the training target."""
    g = torch.Generator().manual_seed(5)
    kp = torch.rand(3, 16, 2, generator=g, dtype=torch.float64) * 40 + 12  # some near the border
    target = gaussian_heatmaps(kp, 64, sigma=0.7)
    torch.testing.assert_close(oracle_log_heatmaps(kp, 64, 0.7).exp().float(), target, atol=1e-7, rtol=0)


def test_symmetry_mixtures_are_rotations_with_the_identity_first():
    from kipode.objects import default_objects

    mixtures = symmetry_mixtures(default_objects())
    assert set(mixtures) == {2, 4}  # the clamp's half turn and the bowl's turns; the others show no symmetry
    for S in mixtures.values():
        torch.testing.assert_close(S[0], torch.eye(3, dtype=S.dtype))
        torch.testing.assert_close(S @ S.transpose(-1, -2), torch.eye(3, dtype=S.dtype).expand_as(S))
    assert mixtures[4].shape[0] == 180 and mixtures[2].shape[0] == 2


# ----------------------------------------------------------------------------- the pose-uncertain oracle

from kipode.oracle import (  # noqa: E402
    TangentGaussian,
    pose_uncertain_log_heatmaps,
    pose_uncertain_oracle,
    pose_uncertainty,
)
from kipode.so3 import geodesic_distance, healpix_grid, nearest, random_rotations  # noqa: E402

_K_PU = torch.tensor([[250.0, 0, 31.5], [0, 250.0, 31.5], [0, 0, 1]], dtype=torch.float64)
_T_PU = torch.tensor([0.0, 0.0, 0.5], dtype=torch.float64)


def _keypoints(n=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(n, 3, generator=g, dtype=torch.float64) - 0.5) * 0.1


def _centre(seed=1):
    return random_rotations(1, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)[0]


def test_pose_uncertain_heatmaps_are_normalised_and_spread_with_the_law():
    kp, law = _keypoints(), TangentGaussian(_centre(), 10.0)
    h = pose_uncertain_log_heatmaps(kp, law, _T_PU, _K_PU, 64, samples=20000,
                                    generator=torch.Generator().manual_seed(2))
    assert h.shape == (8, 64, 64) and h.dtype == torch.float64 and bool(torch.isfinite(h).all())
    torch.testing.assert_close(torch.logsumexp(h.flatten(1), -1), torch.zeros(8, dtype=torch.float64))
    # each heatmap's mean is the mean projection of the law's draws, its spread theirs (plus the blur)
    from kipode.camera import project, transform_points

    uv = project(transform_points(law.sample(20000, generator=torch.Generator().manual_seed(3)), _T_PU, kp),
                 _K_PU)  # (S, N, 2)
    p = h.exp()
    px = torch.arange(64, dtype=torch.float64)
    mean_u = (p.sum(-2) * px).sum(-1)
    var_u = (p.sum(-2) * px**2).sum(-1) - mean_u**2
    torch.testing.assert_close(mean_u, uv[..., 0].mean(0), atol=0.1, rtol=0)
    torch.testing.assert_close(var_u, uv[..., 0].var(0) + 0.5**2 + 1 / 96, atol=0.25, rtol=0.05)
    # reproducible with a seeded generator
    again = pose_uncertain_log_heatmaps(kp, law, _T_PU, _K_PU, 64, samples=20000,
                                        generator=torch.Generator().manual_seed(2))
    torch.testing.assert_close(h, again, atol=0, rtol=0)


def test_a_narrow_law_gives_the_plain_oracle():
    kp, C = _keypoints(), _centre()
    from kipode.camera import project, transform_points

    plain = oracle_log_heatmaps(project(transform_points(C, _T_PU, kp), _K_PU), 64, 1.0)
    for deg, tol in ((1e-3, 0.02), (1.0, 0.1)):
        h = pose_uncertain_log_heatmaps(kp, TangentGaussian(C, deg), _T_PU, _K_PU, 64, samples=5000, blur=1.0,
                                        generator=torch.Generator().manual_seed(4))
        tv = 0.5 * (h.exp() - plain.exp()).abs().sum((-1, -2))  # total variation per keypoint
        assert float(tv.max()) < tol, (deg, tv)


def test_the_exact_distribution_is_normalised_and_peaks_at_the_centre():
    grid = healpix_grid(3, dtype=torch.float64)
    for deg in (10.0, 25.0):
        law = TangentGaussian(_centre(5), deg)
        # the density is w.r.t. the measure of volume pi^2: its Riemann sum over the grid is one
        riemann = float(law.log_density(grid).exp().sum()) * math.pi**2 / len(grid)
        assert riemann == pytest.approx(1.0, abs=0.01)
        # the density is largest at the centre and falls with the angle to it
        others = random_rotations(2000, generator=torch.Generator().manual_seed(6), dtype=torch.float64)
        assert float(law.log_density(law.centre)) > float(law.log_density(others).max())
        angles = geodesic_distance(law.centre, others)
        order = torch.argsort(angles)
        assert bool((law.log_density(others)[order].diff() <= 1e-9).all())
    on_cell = TangentGaussian(healpix_grid(2, dtype=torch.float64)[321], 10.0)
    d = on_cell.distribution(2)
    assert d.recursion == 2 and float(d.mass.sum()) == pytest.approx(1.0, abs=1e-12)
    assert int(d.log_density.argmax()) == 321
    assert law.log_density(others.reshape(4, 500, 3, 3)).shape == (4, 500)


def test_the_exact_density_matches_the_laws_draws():
    """The push-forward density (Jacobian and wrap past pi included) against a histogram of draws."""
    law = TangentGaussian(_centre(7), 50.0)
    draws = law.sample(60000, generator=torch.Generator().manual_seed(8))
    hist = torch.bincount(nearest(1, draws), minlength=576).double() / len(draws)
    d = law.distribution(1)
    kl = float((hist[hist > 0] * (hist[hist > 0].log() - d.mass[hist > 0].log())).sum())
    assert kl < 0.03
    # the draws' mean angle from the centre: E|w| = sigma sqrt(8 / pi) for a narrow law
    narrow = TangentGaussian(_centre(7), 5.0)
    angle = geodesic_distance(narrow.centre, narrow.sample(20000, generator=torch.Generator().manual_seed(9)))
    assert float(angle.mean()) == pytest.approx(math.radians(5.0) * math.sqrt(8 / math.pi), rel=0.02)


def test_the_truth_is_a_draw_of_the_law_around_it():
    g = torch.Generator().manual_seed(10)
    R = _centre(11)
    centres = torch.stack([pose_uncertainty(R, 5.0, generator=g).centre for _ in range(2000)])
    angles = geodesic_distance(centres, R)
    assert float(angles.mean()) == pytest.approx(math.radians(5.0) * math.sqrt(8 / math.pi), rel=0.05)


def test_pose_uncertain_oracle_on_cases():
    from kipode.cases import EvalCase

    kp = _keypoints(16)
    cases = [EvalCase(f"o{i}", torch.zeros(16, 48, 48), kp, _K_PU, _T_PU + 0.003, R, _T_PU)
             for i, R in enumerate(random_rotations(3, generator=torch.Generator().manual_seed(12),
                                                    dtype=torch.float64))]
    new, laws = pose_uncertain_oracle(cases, 10.0, samples=2000, seed=3)
    assert len(new) == len(laws) == 3 and all(isinstance(law, TangentGaussian) for law in laws)
    for c, n in zip(cases, new):
        assert n.log_heatmaps.shape == (16, 48, 48) and n.log_heatmaps.dtype == torch.float32
        torch.testing.assert_close(n.t_est, c.t)  # the true position is known
        assert n.name == c.name and n.R is c.R and c.log_heatmaps.abs().max() == 0  # the input is left alone
    # case i's draws depend on (seed, i) only
    first, _ = pose_uncertain_oracle(cases[:1], 10.0, samples=2000, seed=3)
    torch.testing.assert_close(first[0].log_heatmaps, new[0].log_heatmaps, atol=0, rtol=0)
    other, _ = pose_uncertain_oracle(cases[:1], 10.0, samples=2000, seed=4)
    assert not torch.equal(other[0].log_heatmaps, new[0].log_heatmaps)


def test_pose_uncertain_oracle_rejects_bad_input():
    kp, law = _keypoints(), TangentGaussian(_centre(), 10.0)
    for deg in (0.0, -1.0, 61.0, float("nan"), True):
        with pytest.raises(ValueError, match="deg"):
            TangentGaussian(torch.eye(3), deg)
        with pytest.raises(ValueError, match="deg"):
            pose_uncertainty(torch.eye(3), deg)
    with pytest.raises(ShapeError, match="centre"):
        TangentGaussian(torch.eye(2), 10.0)
    with pytest.raises(TypeError, match="law"):
        pose_uncertain_log_heatmaps(kp, torch.eye(3), _T_PU, _K_PU, 64)
    with pytest.raises(ValueError, match="samples"):
        pose_uncertain_log_heatmaps(kp, law, _T_PU, _K_PU, 64, samples=0)
    with pytest.raises(ValueError, match="blur"):
        pose_uncertain_log_heatmaps(kp, law, _T_PU, _K_PU, 64, blur=0.0)
    with pytest.raises(ValueError, match="size"):
        pose_uncertain_log_heatmaps(kp, law, _T_PU, _K_PU, 1)
    with pytest.raises(ValueError, match="behind the camera"):
        pose_uncertain_log_heatmaps(kp, law, torch.tensor([0.0, 0.0, 0.01]), _K_PU, 64, samples=100)


def test_centred_cases_keep_every_keypoint_well_inside_the_crop():
    from kipode.camera import project, transform_points
    from kipode.keypoints import default_keypoints
    from kipode.oracle import centred_cases

    kp = default_keypoints()
    cases = centred_cases(kp, 3, size=48, span=0.8, names={1: "box"}, seed=4)
    assert len(cases) == 15 and cases[0].name == "box" and cases[-1].name == "obj_5"
    for c in cases:
        uv = project(transform_points(c.R, c.t, c.keypoints), c.K)  # (16, 2)
        radius = float(c.keypoints.norm(dim=-1).max())
        reach = 0.4 * 48 * float(c.t[2]) / (float(c.t[2]) - radius)  # 40 % of the side, with perspective
        assert float((uv - 23.5).norm(dim=-1).max()) <= reach + 1e-6 and bool(((uv > 0) & (uv < 47)).all())
        torch.testing.assert_close(c.log_heatmaps.exp().sum((-1, -2)), torch.ones(16))
        assert torch.equal(c.t, c.t_est)
    again = centred_cases(kp, 3, size=48, seed=4)
    assert all(torch.equal(a.R, b.R) for a, b in zip(cases, again))  # seeded
    with pytest.raises(ValueError, match="span"):
        centred_cases(kp, 1, span=1.5)


def test_a_margin_keeps_the_marginals_of_a_tight_crop():
    """A crop cut close to the object truncates the pose-uncertain marginals; a margin of half a crop
    (the intrinsics shifted to match) keeps every keypoint's mass inside and the truth where it was."""
    from kipode.camera import project, transform_points
    from kipode.keypoints import default_keypoints
    from kipode.oracle import centred_cases, pose_uncertain_oracle

    tight = centred_cases({1: default_keypoints()[1]}, 2, size=32, span=0.95, seed=3)
    plain, _ = pose_uncertain_oracle(tight, 15.0, samples=4000, seed=0)
    wide, laws = pose_uncertain_oracle(tight, 15.0, samples=4000, seed=0, margin=16)
    for p, w, c in zip(plain, wide, tight):
        assert p.log_heatmaps.shape[-1] == 32 and w.log_heatmaps.shape[-1] == 64
        torch.testing.assert_close(w.K[:2, 2], c.K[:2, 2] + 16)
        uv_c = project(transform_points(c.R, c.t, c.keypoints), c.K)
        uv_w = project(transform_points(w.R, w.t, w.keypoints), w.K)
        torch.testing.assert_close(uv_w, uv_c + 16)
        border = torch.zeros(64, 64, dtype=torch.bool)
        border[:, :16] = border[:, 48:] = border[:16] = border[48:] = True  # outside the original crop
        assert float(w.log_heatmaps.exp()[:, border].sum(-1).max()) > 1e-3  # mass the tight crop had lost
    with pytest.raises(ValueError, match="margin"):
        pose_uncertain_oracle(tight, 10.0, samples=100, margin=-1)


# ------------------------------------------------------------------------ the symmetric oracle's exact answer


def _exact_scene(dtype=torch.float64):
    from kipode.so3 import random_rotations
    from tests.helpers import object_keypoints

    R = random_rotations(1, generator=torch.Generator().manual_seed(5), dtype=torch.float64)[0]
    return object_keypoints(16, seed=2).to(dtype), R.to(dtype)


@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_the_exact_answer_with_one_symmetry_is_eq4_of_the_plain_oracle(dtype):
    from kipode.camera import project, transform_points
    from kipode.distribution import rotation_distribution
    from kipode.oracle import symmetric_oracle_distribution
    from tests.helpers import K_CROP, T_OBJ

    kp, R = _exact_scene(dtype)
    identity = torch.eye(3, dtype=dtype)[None]
    exact = symmetric_oracle_distribution(kp, R, T_OBJ, K_CROP, identity, 64, 1, translation_steps=3,
                                          reach_deg=180)
    plain = oracle_log_heatmaps(project(transform_points(R, T_OBJ.to(dtype), kp), K_CROP.to(dtype)), 64)
    eq4 = rotation_distribution(plain, kp, K_CROP, T_OBJ, recursion=1, translation_steps=3,
                                approx="independent")
    assert exact.log_density.dtype == dtype and exact.recursion == 1
    atol = 1e-4 if dtype == torch.float32 else 1e-9
    torch.testing.assert_close(exact.log_density, eq4.log_density, atol=atol, rtol=0)


def test_the_exact_answer_is_the_mixture_of_the_products_and_keeps_both_modes():
    from kipode.camera import project, transform_points
    from kipode.distribution import RotationDistribution
    from kipode.likelihood import grid_log_likelihood
    from kipode.oracle import symmetric_oracle_distribution
    from kipode.so3 import geodesic_distance, healpix_grid
    from tests.helpers import K_CROP, T_OBJ

    kp, R = _exact_scene()
    S = _turns_about_z(2)
    exact = symmetric_oracle_distribution(kp, R, T_OBJ, K_CROP, S, 64, 2, translation_steps=3, reach_deg=180)
    # by hand: Eq. 4 on each component's own Gaussians, summed over the components in log space
    grid = healpix_grid(2, dtype=torch.float64)
    heat = [oracle_log_heatmaps(project(transform_points(R, T_OBJ, kp @ Sj.T), K_CROP), 64) for Sj in S]
    parts = [grid_log_likelihood(h, kp, grid, T_OBJ, K_CROP, 3, 0.010, "independent") for h in heat]
    by_hand = RotationDistribution.from_log_density(2, torch.logsumexp(torch.stack(parts), 0))
    torch.testing.assert_close(exact.log_density, by_hand.log_density, atol=1e-9, rtol=0)
    # and Eq. 4 on the mixture heatmaps gives the same masses: near each mode its keypoints read the
    # one component of that mode (far from both, where the masses vanish, each keypoint reads its nearer one)
    from kipode.distribution import rotation_distribution

    mixed = symmetric_oracle_log_heatmaps(kp, R, T_OBJ, K_CROP, S, 64)
    eq4 = rotation_distribution(mixed, kp, K_CROP, T_OBJ, recursion=2, translation_steps=3,
                                approx="independent")
    torch.testing.assert_close(exact.mass, eq4.mass, atol=1e-6, rtol=0)  # (not far from both modes)
    # all the mass near R or R S (15 degrees), a fair share at each
    near = [float(exact.mass[geodesic_distance(exact.grid, X) < math.radians(15)].sum()) for X in R @ S]
    assert sum(near) > 0.999 and min(near) > 0.3


def test_the_exact_answer_within_reach_is_the_whole_answer():
    import warnings

    from kipode.oracle import symmetric_oracle_distribution
    from tests.helpers import K_CROP, T_OBJ

    kp, R = _exact_scene()
    S = _turns_about_z(8)
    whole = symmetric_oracle_distribution(kp, R, T_OBJ, K_CROP, S, 64, 3, translation_steps=1, reach_deg=180)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the default reach is enough here: no warning
        near = symmetric_oracle_distribution(kp, R, T_OBJ, K_CROP, S, 64, 3, translation_steps=1)
    kept = torch.isfinite(near.log_density)
    assert int(kept.sum()) < len(kept) // 10  # far fewer cells evaluated
    assert float(whole.mass[~kept].sum()) < 1e-9
    likely = kept & (whole.mass > 1e-12)  # far from every mode a cell misses its far components' tails
    torch.testing.assert_close(near.log_density[likely], whole.log_density[likely], atol=1e-9, rtol=0)


def test_the_exact_answer_warns_when_its_reach_is_short_and_rejects_bad_input():
    from kipode.oracle import symmetric_oracle_distribution
    from tests.helpers import K_CROP, T_OBJ

    kp, R = _exact_scene()
    S = _turns_about_z(2)
    with pytest.warns(UserWarning, match="reach_deg"):  # 3 px Gaussians: components far wider than 1 degree
        symmetric_oracle_distribution(kp, R, T_OBJ, K_CROP, S, 64, 3, sigma=3.0, translation_steps=1,
                                      reach_deg=1)
    for bad in (0, -5, 181, math.nan, True, "10"):
        with pytest.raises(ValueError, match="reach_deg"):
            symmetric_oracle_distribution(kp, R, T_OBJ, K_CROP, S, 64, 1, reach_deg=bad)
    with pytest.raises(ValueError, match="symmetries: empty"):
        symmetric_oracle_distribution(kp, R, T_OBJ, K_CROP, torch.zeros(0, 3, 3), 64, 1)
    with pytest.raises(ValueError, match="recursion"):
        symmetric_oracle_distribution(kp, R, T_OBJ, K_CROP, S, 64, -1)
    with pytest.raises(ShapeError, match="t_est"):
        symmetric_oracle_distribution(kp, R, T_OBJ, K_CROP, S, 64, 1, t_est=torch.zeros(2))
