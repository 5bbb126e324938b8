import math

import pytest
import torch

from kipode import ShapeError, so3
from kipode.camera import project, transform_points
from kipode.distribution import (
    LOG_UNIFORM,
    RotationDistribution,
    log_density_bound,
    refined_rotation_distribution,
    rotation_distribution,
)
from kipode.likelihood import pose_log_likelihood, translation_grid
from tests.helpers import (
    BATCH_SHAPES,
    FLOAT_DTYPES,
    GEN,
    K_CROP,
    R_CROP,
    T_OBJ,
    gaussian_log_heatmaps,
    object_keypoints,
    one_thread,  # noqa: F401  (autouse fixture: one intra-op thread)
    pose_log_heatmaps,
    smooth_random_log_heatmaps,
)

SMALL = dict(translation_steps=3, translation_extent=0.002)  # 9 translations: fast eager tests


def test_reference_values():
    assert LOG_UNIFORM == pytest.approx(-2.2895, abs=1e-4)
    assert [round(log_density_bound(s), 1) for s in range(2, 6)] == [6.1, 8.2, 10.3, 12.4]


@pytest.mark.parametrize("s", [0, 1, 2])
def test_uniform_heatmaps_give_the_uniform_density(s):
    h = torch.full((16, R_CROP, R_CROP), -math.log(R_CROP**2), dtype=torch.float64)
    d = rotation_distribution(h, object_keypoints(), K_CROP, T_OBJ, recursion=s, **SMALL)
    assert d.recursion == s and len(d) == so3.grid_size(s)
    torch.testing.assert_close(d.log_density, torch.full_like(d.log_density, LOG_UNIFORM))
    assert float(d.mass.sum()) == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("approx", ["coupled", "independent"])
def test_density_never_exceeds_the_grid_bound(approx):
    kp = object_keypoints()
    R0 = so3.random_rotations(1, generator=GEN(1), dtype=torch.float64)[0]
    h = pose_log_heatmaps(R0, kp, sigma=0.5)  # very sharp: nearly all mass in one cell
    d = rotation_distribution(h, kp, K_CROP, T_OBJ, recursion=2, approx=approx, **SMALL)
    assert float(d.log_density.max()) <= log_density_bound(2) + 1e-9
    assert float(d.mass.sum()) == pytest.approx(1.0, abs=1e-9)
    if approx == "independent":  # a point mass in practice: at the bound
        assert float(d.log_density.max()) > log_density_bound(2) - 0.1


@pytest.mark.parametrize("seed", [2, 3, 4])
def test_gaussian_heatmaps_put_the_mode_within_one_cell(seed):
    kp = object_keypoints()
    R0 = so3.random_rotations(1, generator=GEN(seed), dtype=torch.float64)[0]
    d = rotation_distribution(pose_log_heatmaps(R0, kp, sigma=1.5), kp, K_CROP, T_OBJ, recursion=3, **SMALL)
    assert float(so3.geodesic_distance(d.mode(), R0)) < so3.grid_spacing(3)
    assert float(d.log_likelihood(R0)) > 2.0  # far above uniform


def test_symmetric_keypoints_give_two_equal_modes():
    """Keypoints invariant under a half turn about z: R and R Rz(pi) explain the heatmaps equally."""
    half = object_keypoints(8)
    kp = torch.cat([half, half * torch.tensor([-1.0, -1.0, 1.0], dtype=torch.float64)])
    Rz = torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=torch.float64))
    G = so3.healpix_grid(2, dtype=torch.float64)
    A = G[2000]
    B = A @ Rz  # a grid rotation too: the tilt moves by half a turn
    j = int(so3.nearest(2, B))
    assert float(so3.geodesic_distance(G[j], B)) < 1e-9
    uv = torch.stack([project(transform_points(X, T_OBJ, kp), K_CROP) for X in (A, B)], 1)  # (N, 2, 2)
    d = rotation_distribution(gaussian_log_heatmaps(uv, 1.5), kp, K_CROP, T_OBJ, recursion=2, **SMALL)
    top = torch.topk(d.log_density, 3)
    assert set(top.indices[:2].tolist()) == {2000, j}
    assert float(top.values[0] - top.values[1]) < 1e-6
    assert float(top.values[1] - top.values[2]) > 0.3
    assert float(so3.geodesic_distance(A, B)) == pytest.approx(math.pi)


def test_coupled_stays_calibrated_where_independent_is_overconfident():
    """Heatmaps of a pose 25 degrees off: Eq. 6 keeps the truth above uniform, Eq. 4 falls far below."""
    kp = object_keypoints()
    g = GEN(5)
    Rs = so3.random_rotations(6, generator=g, dtype=torch.float64)
    out = {"coupled": [], "independent": []}
    for R in Rs:
        axis = torch.nn.functional.normalize(torch.randn(3, generator=g, dtype=torch.float64), dim=0)
        h = pose_log_heatmaps(R @ so3.rotvec_to_rotmat(axis * math.radians(25)), kp, sigma=2.0).float()
        for approx, lls in out.items():
            d = rotation_distribution(h, kp, K_CROP, T_OBJ, recursion=2, approx=approx, **SMALL)
            lls.append(float(d.log_likelihood(R)))
    coupled = sum(out["coupled"]) / len(Rs)
    independent = sum(out["independent"]) / len(Rs)
    assert coupled > LOG_UNIFORM
    assert independent < LOG_UNIFORM - 10


@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_fast_path_equals_naive_reference(dtype):
    """Normalising every pose explicitly (pose_log_likelihood on M x T^2 poses) gives the same density."""
    h = smooth_random_log_heatmaps(16, dtype=dtype)
    kp = object_keypoints()
    t_est = T_OBJ + torch.tensor([0.001, 0.002, -0.01], dtype=torch.float64)
    d = rotation_distribution(h, kp, K_CROP, t_est, recursion=1, translation_steps=5,
                              translation_extent=0.004)
    assert d.log_density.dtype == dtype
    G = so3.healpix_grid(1, dtype=torch.float64)
    tg = translation_grid(t_est, 5, 0.004)
    L = pose_log_likelihood(h.double(), kp, G[:, None], tg, K_CROP)  # (576, 25)
    log_mass = torch.logsumexp(L, -1) - torch.logsumexp(L.flatten(), 0)
    naive = log_mass + math.log(len(G) / math.pi**2)
    assert float((d.log_density.double() - naive).abs().max()) < 1e-4


def test_uniform_constructor_and_reading():
    u = RotationDistribution.uniform(2)
    assert u.recursion == 2 and len(u) == 4608
    R = so3.random_rotations(6, generator=GEN(6)).reshape(2, 3, 3, 3)
    torch.testing.assert_close(u.log_likelihood(R), torch.full((2, 3), LOG_UNIFORM))
    torch.testing.assert_close(u.credible_mass(R), torch.ones(2, 3))  # ties: all cells as probable
    # the mean rotation angle of Haar rotations is pi/2 + 2/pi
    assert float(u.spread(torch.eye(3))) == pytest.approx(math.pi / 2 + 2 / math.pi, abs=0.01)
    assert "4608 cells" in repr(u)


def test_point_mass():
    ld = torch.full((576,), -math.inf, dtype=torch.float64)
    ld[123] = 7.0
    d = RotationDistribution.from_log_density(1, ld)
    G = d.grid
    assert float(d.mass[123]) == 1.0 and float(d.mass.sum()) == 1.0
    assert float(d.log_likelihood(G[123])) == pytest.approx(log_density_bound(1))
    assert float(d.log_likelihood(G[5])) == -math.inf
    torch.testing.assert_close(d.mode(), G[123])
    torch.testing.assert_close(d.spread(G[:10]), so3.geodesic_distance(G[:10], G[123]))
    assert float(d.credible_mass(G[123])) == 1.0


def _gaussian_on_grid(s, R0, kappa):
    G = so3.healpix_grid(s, dtype=torch.float64)
    return RotationDistribution.from_log_density(G, -kappa * so3.geodesic_distance(G, R0) ** 2)


def test_gaussian_distribution_reads_as_expected():
    R0 = so3.random_rotations(1, generator=GEN(7), dtype=torch.float64)[0]
    d = _gaussian_on_grid(2, R0, kappa=20.0)
    assert d.recursion == 2  # the grid tensor is recognised as the HEALPix level
    assert int(so3.nearest(2, d.mode())) == int(so3.nearest(2, R0))
    # shifting the log density by a constant changes nothing
    d2 = RotationDistribution.from_log_density(d.grid, d.log_density + 5.0)
    torch.testing.assert_close(d2.log_density, d.log_density)
    # away from the mode the density falls and the credible mass grows
    far = R0 @ so3.rotvec_to_rotmat(torch.tensor([0.0, 0.0, 0.6], dtype=torch.float64))
    assert float(d.log_likelihood(R0)) > float(d.log_likelihood(far))
    assert float(d.credible_mass(R0)) == pytest.approx(float(d.mass.max()))  # the top cell alone
    assert float(d.mass.max()) < float(d.credible_mass(far)) <= 1.0
    assert float(d.spread(R0)) < float(d.spread(far))


def test_credible_mass_is_calibrated_for_samples_of_the_distribution():
    """Rotations drawn from the distribution itself have uniformly distributed credible masses."""
    R0 = so3.random_rotations(1, generator=GEN(8), dtype=torch.float64)[0]
    d = _gaussian_on_grid(2, R0, kappa=3.0)
    c = d.credible_mass(d.sample(4000, generator=GEN(9)))
    for alpha in (0.25, 0.5, 0.75):
        assert float((c <= alpha).double().mean()) == pytest.approx(alpha, abs=0.04)


@pytest.mark.parametrize("batch", BATCH_SHAPES)
def test_reading_batch_shapes(batch):
    d = _gaussian_on_grid(1, torch.eye(3, dtype=torch.float64), kappa=2.0)
    n = math.prod(batch)
    R = so3.random_rotations(n, generator=GEN(10), dtype=torch.float64).reshape(*batch, 3, 3)
    for f in (d.log_likelihood, d.spread, d.credible_mass, d.nearest):
        assert f(R).shape == batch


def test_arbitrary_grid_uses_exhaustive_search():
    G = so3.random_rotations(300, generator=GEN(11), dtype=torch.float64)
    ld = torch.randn(300, generator=GEN(12), dtype=torch.float64)
    d = RotationDistribution.from_log_density(G, ld)
    assert d.recursion is None
    torch.testing.assert_close(d.log_density - d.log_density[0], ld - ld[0])  # shape kept
    assert torch.equal(d.nearest(G[[3, 77]]), torch.tensor([3, 77]))


def test_from_log_density_rejects_bad_input():
    with pytest.raises(ShapeError, match="log_density"):
        RotationDistribution.from_log_density(1, torch.zeros(72))
    with pytest.raises(ValueError, match="log_density"):
        RotationDistribution.from_log_density(0, torch.full((72,), math.nan))
    with pytest.raises(ValueError, match="-inf everywhere"):
        RotationDistribution.from_log_density(0, torch.full((72,), -math.inf))
    with pytest.raises(ValueError, match="grid"):
        RotationDistribution.from_log_density(99, torch.zeros(72))


# --------------------------------------------------------------------------- coarse-to-fine


def _scene(seed, sigma=1.5):
    kp = object_keypoints()
    R0 = so3.random_rotations(1, generator=GEN(seed), dtype=torch.float64)[0]
    return pose_log_heatmaps(R0, kp, sigma=sigma), kp, R0


def test_refined_cells_partition_so3():
    h, kp, R0 = _scene(13)
    d = refined_rotation_distribution(h, kp, K_CROP, T_OBJ, recursion=3, coarse_recursion=1, keep=40, **SMALL)
    assert d.recursion is None and d.levels is not None
    volume = (8.0 ** -d.levels.double()).sum() / 72  # fraction of SO(3) covered
    assert float(volume) == pytest.approx(1.0, abs=1e-12)
    assert len(d) == (576 - 40) + (320 - 40) + 320
    assert float(d.mass.sum()) == pytest.approx(1.0, abs=1e-9)
    # every rotation falls in the cell that is its finest cell's ancestor
    R = so3.random_rotations(500, generator=GEN(14), dtype=torch.float64)
    i = d.nearest(R)
    fine = so3.nearest(3, R)
    lev = d.levels[i]
    assert torch.equal(d.cells[i], torch.div(fine, 8 ** (3 - lev), rounding_mode="floor"))


def test_refined_uniform_stays_uniform():
    h = torch.full((16, R_CROP, R_CROP), -math.log(R_CROP**2), dtype=torch.float64)
    d = refined_rotation_distribution(h, object_keypoints(), K_CROP, T_OBJ, recursion=2, coarse_recursion=0,
                                      keep=9, **SMALL)
    torch.testing.assert_close(d.log_density, torch.full_like(d.log_density, LOG_UNIFORM))


def test_refined_matches_dense_at_the_truth():
    for seed in (15, 16):
        h, kp, R0 = _scene(seed, sigma=2.0)
        dense = rotation_distribution(h, kp, K_CROP, T_OBJ, recursion=3, **SMALL)
        fine = refined_rotation_distribution(h, kp, K_CROP, T_OBJ, recursion=3, coarse_recursion=1, **SMALL)
        assert fine.levels.max() == 3
        assert abs(float(fine.log_likelihood(R0)) - float(dense.log_likelihood(R0))) < 0.1
        assert float(so3.geodesic_distance(fine.mode(), dense.mode())) < 1e-9


def test_refining_everything_is_the_dense_grid():
    h, kp, R0 = _scene(17)
    dense = rotation_distribution(h, kp, K_CROP, T_OBJ, recursion=2, **SMALL)
    full = refined_rotation_distribution(h, kp, K_CROP, T_OBJ, recursion=2, coarse_recursion=0, keep=10**6,
                                         **SMALL)
    assert len(full) == len(dense) and bool((full.levels == 2).all())
    order = torch.argsort(full.cells)
    torch.testing.assert_close(full.log_density[order], dense.log_density)
    R = so3.random_rotations(50, generator=GEN(18), dtype=torch.float64)
    torch.testing.assert_close(full.log_likelihood(R), dense.log_likelihood(R))


def test_refined_rejects_bad_levels():
    h, kp, _ = _scene(19)
    with pytest.raises(ValueError, match="coarse_recursion"):
        refined_rotation_distribution(h, kp, K_CROP, T_OBJ, recursion=2, coarse_recursion=3)
    with pytest.raises(ValueError, match="keep"):
        refined_rotation_distribution(h, kp, K_CROP, T_OBJ, recursion=2, coarse_recursion=1, keep=0)
    with pytest.raises(ValueError, match="recursion"):
        rotation_distribution(h, kp, K_CROP, T_OBJ, recursion=-1)


# --------------------------------------------------------------------------- callable approximations, KL


@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
@pytest.mark.parametrize(("builtin", "by_hand"), [("coupled", lambda p: p.mean(-1)),
                                                   ("independent", lambda p: p.sum(-1)),
                                                   (8.0, lambda p: p.sum(-1) / 8.0)],
                         ids=["coupled", "independent", "tau8"])
def test_a_callable_equal_to_a_builtin_gives_its_distribution(dtype, builtin, by_hand):
    h, kp, R0 = _scene(30, sigma=2.0)
    h = h.to(dtype)
    kw = dict(translation_steps=3, translation_extent=0.004)
    want = rotation_distribution(h, kp, K_CROP, T_OBJ, recursion=2, approx=builtin, **kw)
    got = rotation_distribution(h, kp, K_CROP, T_OBJ, recursion=2, approx=by_hand, **kw)
    assert got.log_density.dtype == dtype
    torch.testing.assert_close(got.log_density, want.log_density, atol=1e-5, rtol=0)
    fine = dict(recursion=3, coarse_recursion=1, keep=30, **kw)
    want = refined_rotation_distribution(h, kp, K_CROP, T_OBJ, approx=builtin, **fine)
    got = refined_rotation_distribution(h, kp, K_CROP, T_OBJ, approx=by_hand, **fine)
    assert torch.equal(got.cells, want.cells)
    torch.testing.assert_close(got.log_density, want.log_density, atol=1e-5, rtol=0)


def test_the_robust_distribution_is_normalised_and_wider_than_the_coupled():
    h, kp, R0 = _scene(31, sigma=1.5)
    coupled = rotation_distribution(h, kp, K_CROP, T_OBJ, recursion=2, **SMALL)
    robust = rotation_distribution(h, kp, K_CROP, T_OBJ, recursion=2, approx="robust", **SMALL)
    assert float(robust.mass.sum()) == pytest.approx(1.0, abs=1e-9)
    # the outlier floor keeps mass far from the mode: a wider spread, a lower peak
    assert float(robust.spread(R0)) > float(coupled.spread(R0))
    assert float(robust.log_density.max()) < float(coupled.log_density.max())


def test_kl_divergence():
    from kipode.distribution import kl_divergence

    h, kp, R0 = _scene(32, sigma=2.0)
    p = rotation_distribution(h, kp, K_CROP, T_OBJ, recursion=1, **SMALL)
    q = rotation_distribution(h, kp, K_CROP, T_OBJ, recursion=1, approx="independent", **SMALL)
    u = RotationDistribution.uniform(1, dtype=torch.float64)
    assert kl_divergence(p, p) == 0.0 and kl_divergence(p, q) > 0 and kl_divergence(q, p) > 0
    # against the uniform distribution: log M - entropy
    entropy = -float((p.mass * p.mass.log()).sum())
    assert kl_divergence(p, u) == pytest.approx(math.log(576) - entropy, abs=1e-9)
    # another partition is read at p's cells: the dense grid refined everywhere is the dense grid
    full = refined_rotation_distribution(h, kp, K_CROP, T_OBJ, recursion=1, coarse_recursion=0, keep=10**6,
                                         **SMALL)
    assert kl_divergence(p, full) == pytest.approx(0.0, abs=1e-9)
    zero = torch.full((576,), -math.inf, dtype=torch.float64)
    zero[0] = 0.0
    assert kl_divergence(p, RotationDistribution.from_log_density(1, zero)) == math.inf
    with pytest.raises(TypeError, match="p, q"):
        kl_divergence(p, p.log_density)
    # p with cells of no mass (an exact answer known only near its modes) against another partition:
    # only p's cells with mass count, each read from q's cell holding it
    some = p.log_density.clone()
    some[p.mass < float(p.mass.median())] = -math.inf
    sparse = RotationDistribution.from_log_density(1, some)
    coarse_to_fine = refined_rotation_distribution(h, kp, K_CROP, T_OBJ, recursion=1, coarse_recursion=0,
                                                   keep=20, **SMALL)
    keep = sparse.mass > 0
    by_hand = float((sparse.mass[keep] * (sparse.log_density[keep]
                                          - coarse_to_fine.log_likelihood(sparse.grid[keep]))).sum())
    assert kl_divergence(sparse, coarse_to_fine) == pytest.approx(by_hand, abs=1e-12)
