"""kipode.calibration: credible masses and the coverage of highest-density regions.

Known answers: the uniform distribution (every cell ties, so the randomised credible mass is
uniform on [0, 1]), a point mass (0 to 1 in its cell, exactly 1 outside it), hand-counted
coverages, and a brute-force count of the mass more probable than a cell, ties included.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from kipode import ShapeError
from kipode.calibration import (
    DEFAULT_LEVELS,
    check_levels,
    coverage,
    credible_mass_bounds,
    level_key,
    nearest_cells,
    randomized_credible_mass,
)
from kipode.distribution import RotationDistribution
from kipode.so3 import geodesic_distance, healpix_grid, random_rotations, rotvec_to_rotmat
from tests.helpers import BATCH_SHAPES, FLOAT_DTYPES, GEN

BAD_LEVELS = [(0.0,), (1.5,), (float("nan"),), (), (0.5, 1.0), (-0.1,), (float("inf"),)]


def _concentrated(recursion: int, centre: torch.Tensor, kappa: float) -> RotationDistribution:
    """A von-Mises-Fisher-like density exp(kappa cos(angle to centre)) on the grid."""
    grid = healpix_grid(recursion, dtype=torch.float64)
    cos = ((grid * centre).sum((-1, -2)) - 1) / 2
    return RotationDistribution.from_log_density(recursion, kappa * cos)


def _point_mass(recursion: int, j: int, dtype=torch.float64) -> RotationDistribution:
    """All the mass on cell ``j``: log density ``-inf`` everywhere else."""
    ld = torch.full((72 * 8**recursion,), -math.inf, dtype=dtype)  # 72 * 8**s cells at recursion s
    ld[j] = 0.0
    return RotationDistribution.from_log_density(recursion, ld)


# ----------------------------------------------------------------------------- levels


def test_level_key():
    assert [level_key(a) for a in DEFAULT_LEVELS] == ["0.5", "0.9", "0.95"]
    assert level_key(0.001) == "0.001" and level_key(np.float32(0.5)) == "0.5"
    for a in (0.1, 0.25, 0.5, 0.68, 0.9, 0.95, 0.99):
        assert float(level_key(a)) == a  # the key reads back as the level


def test_check_levels_returns_floats():
    out = check_levels([0.5, np.float32(0.25), torch.tensor(0.9, dtype=torch.float64)])
    assert out == (0.5, 0.25, pytest.approx(0.9)) and all(type(x) is float for x in out)
    assert check_levels(torch.tensor([0.5, 0.9])) == (0.5, pytest.approx(0.9))
    assert check_levels(DEFAULT_LEVELS) == DEFAULT_LEVELS


@pytest.mark.parametrize("levels", BAD_LEVELS, ids=repr)
def test_bad_levels_are_named(levels):
    with pytest.raises(ValueError, match="levels"):
        check_levels(levels)
    with pytest.raises(ValueError, match="levels"):
        coverage([0.2, 0.7], levels)


def test_levels_must_be_a_sequence():
    with pytest.raises(ValueError, match="levels: expected a sequence"):
        check_levels(0.5)


# ----------------------------------------------------------------------------- coverage


def test_coverage_counts_masses_at_or_below_each_level():
    c = torch.tensor([0.0, 0.5, 0.51, 0.9, 0.97, 1.0])
    assert coverage(c, (0.5, 0.9, 0.95)) == {0.5: 2 / 6, 0.9: 4 / 6, 0.95: 4 / 6}
    # uniform credible masses (what a calibrated method gives) cover each level in proportion
    u = torch.rand(20000, generator=torch.Generator().manual_seed(0))
    for a, f in coverage(u).items():
        assert abs(f - a) < 0.015
    with pytest.raises(ValueError, match="levels"):
        coverage(c, (0.5, 1.0))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        coverage([0.2, 1.5])
    with pytest.raises(ValueError, match="empty"):
        coverage([])
    with pytest.raises(ValueError, match="finite"):
        coverage([float("nan")])


@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_coverage_is_the_hand_counted_fraction(dtype):
    # masses exact in float32 too, one of them on a level (at or below counts as inside)
    c = torch.tensor([[0.0625, 0.25, 0.4375], [0.625, 0.9375, 0.984375]], dtype=dtype)  # flattened
    # at or below 0.25: 2 of 6; 0.5: 3; 0.95: 5; 0.995: 6
    got = coverage(c, (0.25, 0.5, 0.95, 0.995))
    assert list(got) == [0.25, 0.5, 0.95, 0.995]  # the keys: the levels, in the order given
    assert got == {0.25: 2 / 6, 0.5: 3 / 6, 0.95: 5 / 6, 0.995: 1.0}
    assert coverage(c[0].tolist(), levels=[0.4]) == {0.4: 2 / 3}  # a list of floats
    assert coverage(np.array([0.7]), levels=[0.5]) == {0.5: 0.0}
    assert coverage(0.25, levels=[0.5]) == {0.5: 1.0}  # one image


def test_coverage_accepts_rounding_just_past_one_and_rejects_negative_masses():
    c = torch.tensor([1.0 + 1e-7, 0.2], dtype=torch.float32)  # a float32 sum may overshoot 1
    assert coverage(c, (0.5,)) == {0.5: 0.5}
    with pytest.raises(ValueError, match=r"credible_masses: values must lie in \[0, 1\]"):
        coverage([-0.01, 0.5])
    with pytest.raises(ValueError, match="credible_masses"):
        coverage([0.5, math.inf])


# ----------------------------------------------------------------------------- nearest cells


def test_nearest_cells_uses_the_distributions_own_search():
    d = _concentrated(1, torch.eye(3, dtype=torch.float64), kappa=3.0)
    R = random_rotations(40, generator=GEN(0), dtype=torch.float64)
    torch.testing.assert_close(nearest_cells(d, R), d.nearest(R), rtol=0, atol=0)


@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_nearest_cells_without_a_nearest_method(dtype):
    """Any object with a ``grid`` (and optionally a ``recursion``): the HEALPix search for a whole
    level, the exhaustive one for any other set of rotations; both agree with brute force."""
    grid = healpix_grid(1, dtype=dtype)
    R = random_rotations(30, generator=GEN(1), dtype=torch.float64)  # another dtype than the grid's
    brute = torch.argmin(geodesic_distance(R[:, None].to(torch.float64), grid[None].to(torch.float64)), -1)
    whole = nearest_cells(SimpleNamespace(grid=grid, recursion=1), R)
    assert whole.dtype == torch.long and whole.shape == (30,)
    torch.testing.assert_close(whole, brute, rtol=0, atol=0)
    torch.testing.assert_close(nearest_cells(SimpleNamespace(grid=grid), R), brute, rtol=0, atol=0)
    # a subset of the level (not a whole level, whatever its recursion says): exhaustive search
    sub = grid[::5]
    brute_sub = torch.argmin(geodesic_distance(R[:, None].to(torch.float64), sub[None].to(torch.float64)), -1)
    got = nearest_cells(SimpleNamespace(grid=sub, recursion=1), R)
    torch.testing.assert_close(got, brute_sub, rtol=0, atol=0)
    # every grid rotation is its own cell
    idx = torch.tensor([0, 7, 100, 575])
    torch.testing.assert_close(nearest_cells(SimpleNamespace(grid=grid, recursion=1), grid[idx]), idx)


# ----------------------------------------------------------------------------- credible mass bounds


@pytest.mark.parametrize("batch", BATCH_SHAPES)
@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_uniform_distribution_ties_everywhere(batch, dtype):
    u = RotationDistribution.uniform(1, dtype=dtype)
    n = math.prod(batch)
    R = random_rotations(n, generator=GEN(2), dtype=dtype).reshape(*batch, 3, 3)
    lo, hi = credible_mass_bounds(u, R)
    assert lo.shape == batch and hi.shape == batch and lo.dtype == hi.dtype == torch.float64
    # every cell ties with R's cell: the credible mass could be anything in [0, 1]
    torch.testing.assert_close(lo, torch.zeros(batch, dtype=torch.float64))
    torch.testing.assert_close(hi, torch.ones(batch, dtype=torch.float64))
    c = randomized_credible_mass(u, R, generator=GEN(3))
    assert c.shape == batch and c.dtype == torch.float64


def test_randomized_credible_mass_of_the_uniform_distribution_is_uniform():
    """Many random truths under the uniform distribution: coverage at level a is about a, at
    every level (the empirical CDF of the credible masses is the identity)."""
    u = RotationDistribution.uniform(1, dtype=torch.float64)
    n = 20000
    R = random_rotations(n, generator=GEN(4), dtype=torch.float64)
    c = randomized_credible_mass(u, R, generator=GEN(5))
    levels = tuple(k / 20 for k in range(1, 20))
    for a, f in coverage(c, levels).items():
        assert abs(f - a) < 0.015, (a, f)  # binomial sd at n = 20 000: <= 0.0036
    # and the masses spread over all of [0, 1], not bunched at a bound
    assert float(c.min()) < 0.001 and float(c.max()) > 0.999


def test_point_mass_bounds_in_and_outside_its_cell():
    j = 23
    d = _point_mass(0, j)
    lo, hi = credible_mass_bounds(d, d.grid[j])
    assert (float(lo), float(hi)) == (0.0, 1.0)  # nothing more probable; its own cell holds all the mass
    # truths near the cell's centre read the same cell; all others have every bit of mass above them
    near = d.grid[j] @ rotvec_to_rotmat(0.02 * torch.randn(20, 3, generator=GEN(6), dtype=torch.float64))
    R = torch.cat([random_rotations(500, generator=GEN(6), dtype=torch.float64), near])
    inside = d.nearest(R) == j
    assert bool(inside[-20:].all()) and 20 <= int(inside.sum()) < len(R)
    lo, hi = credible_mass_bounds(d, R)
    assert bool((lo[inside] == 0.0).all()) and bool((hi[inside] == 1.0).all())
    assert bool((lo[~inside] == 1.0).all()) and bool((hi[~inside] == 1.0).all())
    c = randomized_credible_mass(d, R, generator=GEN(7))
    assert bool((c[~inside] == 1.0).all())  # outside: never in a credible region below level 1
    assert coverage(c[~inside], (0.5, 0.9, 0.95)) == {0.5: 0.0, 0.9: 0.0, 0.95: 0.0}


def test_a_dominant_cell_gives_near_zero_bounds_inside_and_one_outside():
    """Not quite a point mass: the cell holds 1 - 1e-9 of the mass, the rest spread evenly."""
    j, M = 40, 576
    ld = torch.full((M,), 0.0, dtype=torch.float64)
    ld[j] = math.log(M - 1) + math.log(1e9)  # mass ratio 1e9 : 1 against all the others together
    d = RotationDistribution.from_log_density(1, ld)
    lo, hi = credible_mass_bounds(d, d.grid[j])
    assert float(lo) == 0.0 and float(hi) == pytest.approx(1.0, abs=1e-8)
    lo, hi = credible_mass_bounds(d, d.grid[j + 1])
    assert float(lo) == pytest.approx(1.0, abs=1e-8) and float(hi) == pytest.approx(1.0, abs=1e-12)


def test_credible_mass_of_a_concentrated_density():
    centre = random_rotations(1, generator=torch.Generator().manual_seed(2), dtype=torch.float64)[0]
    d = _concentrated(2, centre, kappa=5.0)
    lo, hi = credible_mass_bounds(d, d.mode())
    assert float(lo) == 0.0 and float(hi) < 0.015  # the mode: nothing is more probable
    far = centre @ torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))  # 180 deg away
    assert float(credible_mass_bounds(d, far)[0]) > 0.99
    # agreement with a second way: density falls with the angle to the centre, so the mass more
    # probable than a rotation is the mass of the cells closer to the centre than its cell
    g = torch.Generator().manual_seed(3)
    R = random_rotations(50, generator=g, dtype=torch.float64)
    ang = geodesic_distance(d.grid, centre)  # (M,)
    cell = d.nearest(R)
    closer = (ang[None, :] < ang[cell][:, None] - 1e-9).to(torch.float64) @ d.mass
    lo, hi = credible_mass_bounds(d, R)
    torch.testing.assert_close(lo, closer, atol=1e-9, rtol=0)
    # the inclusive bound is the distribution's own credible_mass
    torch.testing.assert_close(hi, d.credible_mass(R).to(torch.float64), atol=1e-9, rtol=0)


@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_bounds_with_tie_groups_match_brute_force(dtype):
    """Log densities rounded to 4 values: four tie groups. lo counts the strictly denser cells'
    mass, hi adds the whole tie group, both against a direct sum over the cells."""
    M = 576
    ld = torch.randint(0, 4, (M,), generator=GEN(8)).to(dtype)
    d = RotationDistribution.from_log_density(1, ld)
    R = random_rotations(200, generator=GEN(9), dtype=dtype)
    cell = d.nearest(R)
    logd, mass = d.log_density.to(torch.float64), d.mass.to(torch.float64)
    mine = logd[cell][:, None]
    want_lo = ((logd[None] > mine).to(torch.float64) * mass).sum(-1)
    want_hi = ((logd[None] >= mine).to(torch.float64) * mass).sum(-1)
    lo, hi = credible_mass_bounds(d, R)
    torch.testing.assert_close(lo, want_lo, atol=1e-6, rtol=0)
    torch.testing.assert_close(hi, want_hi, atol=1e-6, rtol=0)
    assert bool((hi - lo > 10 * d.mass[cell].to(torch.float64)).all())  # a group, not just the cell
    c = randomized_credible_mass(d, R, generator=GEN(10))
    assert bool(((c >= lo) & (c <= hi)).all())


def test_credible_mass_bounds_reject_bad_rotations():
    u = RotationDistribution.uniform(0)
    with pytest.raises(ShapeError, match="R"):
        credible_mass_bounds(u, torch.eye(4))
    with pytest.raises(ShapeError, match="R"):
        randomized_credible_mass(u, torch.zeros(2, 3))
    assert issubclass(ShapeError, ValueError)


# ----------------------------------------------------------------------------- randomised masses


def test_randomized_credible_mass_is_reproducible_with_a_seeded_generator():
    d = RotationDistribution.uniform(1, dtype=torch.float64)
    R = random_rotations(100, generator=GEN(11), dtype=torch.float64)
    a = randomized_credible_mass(d, R, generator=GEN(12))
    torch.testing.assert_close(a, randomized_credible_mass(d, R, generator=GEN(12)), rtol=0, atol=0)
    assert not torch.equal(a, randomized_credible_mass(d, R, generator=GEN(13)))
    assert randomized_credible_mass(d, R).shape == (100,)  # the global generator when none is given


def test_randomized_credible_mass_without_ties_stays_in_its_cell():
    """No ties: ``hi - lo`` is the mass of the truth's own cell, and ``c`` lies in that interval."""
    # a centre off the grid's symmetries: no two cells at exactly the same angle from it
    centre = random_rotations(1, generator=GEN(16), dtype=torch.float64)[0]
    d = _concentrated(1, centre, kappa=7.0)
    assert len(torch.unique(d.log_density)) == len(d)
    R = random_rotations(100, generator=GEN(14), dtype=torch.float64)
    lo, hi = credible_mass_bounds(d, R)
    torch.testing.assert_close(hi - lo, d.mass[d.nearest(R)], atol=1e-12, rtol=0)
    c = randomized_credible_mass(d, R, generator=GEN(15))
    assert bool(((c >= lo) & (c <= hi)).all())


@pytest.mark.parametrize("kappa", [3.0, 40.0])
def test_coverage_of_samples_from_the_distribution_itself_matches_the_levels(kappa):
    centre = torch.eye(3, dtype=torch.float64)
    d = _concentrated(2, centre, kappa)
    g = torch.Generator().manual_seed(4)
    R = d.sample(3000, generator=g)
    c = randomized_credible_mass(d, R, generator=g)
    for a, f in coverage(c, (0.1, 0.5, 0.9, 0.95)).items():
        assert abs(f - a) < 0.03, (a, f)  # binomial sd at n = 3000: <= 0.009
    # the same truths under an overconfident distribution (sharper than the truth) are covered less
    sharp = _concentrated(2, centre, 4 * kappa)
    c_sharp = randomized_credible_mass(sharp, R, generator=g)
    assert coverage(c_sharp)[0.5] < 0.4


def test_tempering_never_lowers_coverage():
    """Eq. 6 is Eq. 4 to the power 1/N: the same order of cells, flatter. The mass of every
    superlevel set shrinks, so each truth's credible mass can only fall and coverage only rise."""
    g = torch.Generator().manual_seed(6)
    grid = healpix_grid(2, dtype=torch.float64)
    centres = random_rotations(6, generator=g, dtype=torch.float64)
    log_p = torch.logsumexp(8.0 * ((grid[None] * centres[:, None]).sum((-1, -2)) - 1) / 2, 0)  # (M,)
    independent = RotationDistribution.from_log_density(2, 16 * log_p)
    truths = random_rotations(300, generator=g, dtype=torch.float64)
    c_ind = credible_mass_bounds(independent, truths)[0]
    previous = c_ind
    for tau in (2.0, 4.0, 16.0):
        d = RotationDistribution.from_log_density(2, 16 * log_p / tau)
        c = credible_mass_bounds(d, truths)[0]
        assert bool((c <= previous + 1e-12).all())
        previous = c
    cov_c, cov_i = coverage(previous), coverage(c_ind)
    assert all(cov_c[a] >= cov_i[a] for a in cov_c) and cov_c[0.9] > cov_i[0.9]


# ----------------------------------------------------------------------------- the calibrated tau


def _pose_uncertain_cases(n_per_object: int, seed: int, deg: float = 10.0, r: int = 48):
    """Cases of kipode's procedural objects at random rotations, with the pose-uncertain oracle's heatmaps
    (no rendering: the oracle needs only keypoints, the crop's K and the true pose)."""
    from kipode.keypoints import default_keypoints
    from kipode.objects import procedural_names
    from kipode.oracle import centred_cases, pose_uncertain_oracle

    cases = centred_cases(default_keypoints(), n_per_object, size=r, names=procedural_names(), seed=seed)
    return pose_uncertain_oracle(cases, deg, samples=20000, seed=seed)


def test_default_taus_run_from_independent_to_coupled():
    from kipode.calibration import default_taus

    taus = default_taus(16)
    assert taus[0] == 1.0 and taus[-1] == pytest.approx(16.0) and len(taus) == 13
    assert all(b > a for a, b in zip(taus, taus[1:]))
    assert default_taus(8, per_octave=1) == pytest.approx((1.0, 2.0, 4.0, 8.0))
    with pytest.raises(ValueError, match="n_keypoints"):
        default_taus(1)


def test_fit_tau_on_the_pose_uncertain_oracle_lies_between_independent_and_coupled():
    """For a Gaussian rotation law the product of the 16 marginals is about 2N/3 times too confident:
    both fitted taus lie strictly between 1 (Eq. 4) and N = 16 (Eq. 6)."""
    from kipode.calibration import TauFit, fit_tau

    cases, _ = _pose_uncertain_cases(2, seed=40)
    fit = fit_tau(cases, recursion=2, translation_steps=1)
    assert isinstance(fit, TauFit) and fit.n_cases == 10 and len(fit.taus) == len(fit.mean_ll) == 13
    assert 1.0 < fit.tau_mean_ll < 16.0 and 1.0 < fit.tau_coverage < 16.0
    assert fit.tau_coverage in fit.taus
    best = fit.taus[max(range(13), key=lambda i: fit.mean_ll[i])]
    k = fit.taus.index(best)
    assert fit.taus[k - 1] < fit.tau_mean_ll < fit.taus[k + 1]  # refined between the best's neighbours
    # the independent product is overconfident: its coverage is the lowest, the coupled one's the highest
    assert fit.coverage[0][0.9] <= fit.coverage[-1][0.9] and fit.mean_ll[0] < max(fit.mean_ll)
    js = fit.to_json()
    assert set(js) == {"tau_mean_ll", "tau_coverage", "n_cases", "taus", "mean_ll", "coverage"}
    assert set(js["coverage"][0]) == {"0.5", "0.9", "0.95"}
    assert "meanLL-optimal tau" in fit.table() and "<- coverage" in fit.table()
    # a grid of our own, in any order
    own = fit_tau(cases, taus=[8, 2, 4], recursion=2, translation_steps=1)
    assert own.taus == (2.0, 4.0, 8.0) and 2.0 <= own.tau_mean_ll <= 8.0


def test_fit_tau_rejects_bad_input():
    from kipode.calibration import fit_tau

    cases, _ = _pose_uncertain_cases(1, seed=41)
    with pytest.raises(ValueError, match="cases: empty"):
        fit_tau([])
    for bad in ([0.0], [-1.0, 2.0], ["x"], []):
        with pytest.raises(ValueError, match="taus"):
            fit_tau(cases[:1], taus=bad, recursion=0, translation_steps=1)
    with pytest.raises(ValueError, match="levels"):
        fit_tau(cases[:1], levels=(1.5,), recursion=0, translation_steps=1)
