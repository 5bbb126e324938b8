"""Tests of kipode.toy against analytic answers: Bessel-function identities, von Mises
entropies and divergences, Gaussian limits, and agreement of closed forms with brute force."""

import dataclasses
import math

import pytest
import torch
from scipy import special, stats

from kipode import ShapeError, toy
from tests.helpers import BATCH_SHAPES, FLOAT_DTYPES


def a1(kappa: float) -> float:
    """Mean resultant length of a von Mises: I1(kappa) / I0(kappa)."""
    return float(special.i1e(kappa) / special.i0e(kappa))


def grid_for(world):
    return toy.angle_grid(toy.quadrature_size(world), dtype=world.dtype)


def circular_moment(log_density, grid):
    """First trigonometric moment E[e^{i theta}] of a normalised density on the grid."""
    P = torch.softmax(log_density, -1)
    return complex(float((P * torch.cos(grid)).sum()), float((P * torch.sin(grid)).sum()))


@pytest.fixture(scope="module")
def strong():
    """Strongly coupled: a two-mode pose ambiguity much wider (in pixels) than the noise."""
    return toy.make_world(6, radius=10.0, sigma=0.3, means=(0.3, 0.3 + math.pi), kappas=(40.0, 40.0),
                          weights=(0.65, 0.35), seed=1)


@pytest.fixture(scope="module")
def loose():
    """Loosely coupled: the pose is nearly certain, the keypoint noise dominates."""
    return toy.make_world(6, radius=10.0, sigma=1.0, means=(0.3,), kappas=(1e5,), seed=1)


# ----------------------------------------------------------------------------- the world


def test_make_world_is_seeded_and_validated():
    w1 = toy.make_world(5, sigma=0.5, seed=3)
    w2 = toy.make_world(5, sigma=2.0, kappas=(3.0,), image_size=48, seed=3)
    w3 = toy.make_world(5, seed=4)
    torch.testing.assert_close(w1.keypoints, w2.keypoints)
    assert not torch.allclose(w1.keypoints, w3.keypoints)
    assert bool(((w1.radii >= 5.0) & (w1.radii <= 10.0)).all())
    assert w1.rho == pytest.approx(float(w1.radii.square().sum().sqrt()))
    assert float(w1.weights.sum()) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="sigma"):
        toy.make_world(3, sigma=0.0)
    with pytest.raises(ValueError, match="radius"):
        toy.make_world(3, radius=15.0, image_size=32)
    with pytest.raises(ValueError, match="n_keypoints"):
        toy.make_world(0)
    with pytest.raises(ValueError, match="weights"):
        toy.make_world(3, means=(0.0, 1.0), kappas=(1.0, 1.0), weights=(1.0, -1.0))
    with pytest.raises(ValueError, match="kappas"):
        toy.make_world(3, kappas=(-1.0,))
    with pytest.raises(ValueError, match="means, kappas, weights"):
        toy.make_world(3, means=(0.0, 1.0), kappas=(1.0,))
    with pytest.raises(ValueError, match="sigma"):
        dataclasses.replace(w1, sigma=-1.0)
    with pytest.raises(ShapeError, match="keypoints"):
        dataclasses.replace(w1, keypoints=torch.zeros(3, 3))


@pytest.mark.parametrize("batch", BATCH_SHAPES)
def test_keypoints_at_is_a_rotation_about_the_pin(batch):
    w = toy.make_world(4)
    g = torch.Generator().manual_seed(0)
    theta = torch.rand(batch, generator=g, dtype=torch.float64) * 6.0 - 3.0
    k = toy.keypoints_at(w, theta)
    assert k.shape == (*batch, 4, 2)
    # distances between keypoints and to the pin are kept
    d = k - w.centre
    torch.testing.assert_close(d.norm(dim=-1), w.radii.expand(*batch, 4))
    torch.testing.assert_close(torch.cdist(k, k), torch.cdist(w.keypoints, w.keypoints).expand(*batch, 4, 4))
    torch.testing.assert_close(toy.keypoints_at(w, theta + 2 * math.pi), k)
    torch.testing.assert_close(toy.keypoints_at(w, 0.0), w.keypoints + w.centre)
    # a quarter turn maps (x, y) to (-y, x)
    q = toy.keypoints_at(w, math.pi / 2) - w.centre
    torch.testing.assert_close(q, torch.stack([-w.keypoints[:, 1], w.keypoints[:, 0]], -1))


def test_von_mises_mixture_density_matches_formula_and_integrates_to_one():
    theta = toy.angle_grid(512)
    mu, ka, wt = [0.5, -2.0], [3.0, 80.0], [0.3, 0.7]
    got = toy.von_mises_mixture_log_density(theta, mu, ka, wt).exp()
    want = sum(w * torch.exp(k * torch.cos(theta - m)) / (2 * math.pi * special.i0(k))
               for m, k, w in zip(mu, ka, wt))
    torch.testing.assert_close(got, want)
    assert float(got.sum() * 2 * math.pi / 512) == pytest.approx(1.0, abs=1e-12)
    uniform = toy.von_mises_mixture_log_density(theta, [0.0], [0.0], [1.0])
    torch.testing.assert_close(uniform, torch.full_like(theta, -math.log(2 * math.pi)))
    with pytest.raises(ValueError, match="kappas"):
        toy.von_mises_mixture_log_density(theta, [0.0], [-1.0], [1.0])


@pytest.mark.parametrize("kappa", [0.0, 0.5, 5.0, 500.0, 1e5])
def test_sample_poses_has_the_von_mises_moments(kappa):
    mu = 1.2
    w = toy.make_world(3, means=(mu,), kappas=(kappa,))
    n = 20000
    theta = toy.sample_poses(w, n, generator=torch.Generator().manual_seed(0))
    assert theta.shape == (n,) and bool(((theta >= -math.pi) & (theta < math.pi)).all())
    c, s = torch.cos(theta - mu), torch.sin(theta - mu)
    # E[cos(theta - mu)] = I1/I0, E[sin(theta - mu)] = 0, within 5 standard errors
    assert abs(float(c.mean()) - a1(kappa)) < 5 * float(c.std()) / math.sqrt(n) + 1e-12
    assert abs(float(s.mean())) < 5 * float(s.std()) / math.sqrt(n) + 1e-12


def test_sample_poses_mixture_weights_and_seed():
    w = toy.make_world(3, means=(0.0, math.pi), kappas=(200.0, 200.0), weights=(0.7, 0.3))
    n = 20000
    theta = toy.sample_poses(w, n, generator=torch.Generator().manual_seed(5))
    frac = float((torch.cos(theta) > 0).double().mean())
    assert abs(frac - 0.7) < 5 * math.sqrt(0.7 * 0.3 / n)
    again = toy.sample_poses(w, n, generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(theta, again)
    assert toy.sample_poses(w, 0).shape == (0,)
    with pytest.raises(ValueError, match="n"):
        toy.sample_poses(w, -1)


# ------------------------------------------------------------------ joint, marginals, posterior


@pytest.mark.parametrize("batch", BATCH_SHAPES)
def test_joint_closed_form_matches_brute_force_quadrature(strong, batch):
    g = torch.Generator().manual_seed(1)
    _, k = toy.sample_keypoints(strong, math.prod(batch), generator=g)
    k = k.reshape(*batch, 6, 2) + torch.randn(*batch, 6, 2, generator=g, dtype=torch.float64)  # off the curve
    got = toy.joint_log_density(strong, k)
    assert got.shape == batch
    torch.testing.assert_close(got, toy.joint_log_density_quadrature(strong, k), rtol=0, atol=1e-9)


@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_world_dtype_is_followed(dtype):
    w64 = toy.make_world(4, sigma=1.0, kappas=(20.0,))
    w = dataclasses.replace(w64, keypoints=w64.keypoints.to(dtype))
    assert w.dtype == dtype and w.means.dtype == dtype
    theta = torch.tensor([0.1, -0.7])
    k = toy.keypoints_at(w, theta)
    for out, ref in [(toy.joint_log_density(w, k), toy.joint_log_density(w64, k.double())),
                     (toy.marginal_log_density(w, k), toy.marginal_log_density(w64, k.double()))]:
        assert out.dtype == dtype
        torch.testing.assert_close(out.double(), ref, rtol=1e-4, atol=1e-3)


def test_joint_rejects_bad_configurations(strong):
    with pytest.raises(ShapeError, match="k"):
        toy.joint_log_density(strong, torch.zeros(5, 2))
    with pytest.raises(ValueError, match="k: must be finite"):
        toy.joint_log_density(strong, torch.full((6, 2), float("nan")))
    with pytest.raises(ShapeError, match="points"):
        toy.marginal_log_density(strong, torch.zeros(3, 2))


def test_joint_of_one_keypoint_is_its_marginal_and_integrates_to_one():
    w = toy.make_world(1, radius=6.0, sigma=1.0, means=(0.0, 2.0), kappas=(5.0, 30.0), weights=(0.5, 0.5))
    x = torch.arange(-0.5, 32.0, 0.25, dtype=torch.float64)
    v, u = torch.meshgrid(x, x, indexing="ij")
    pts = torch.stack([u, v], -1)[..., None, :]  # (H, W, 1, 2)
    joint = toy.joint_log_density(w, pts)
    torch.testing.assert_close(joint, toy.marginal_log_density(w, pts)[..., 0])
    assert float(joint.exp().sum() * 0.25 ** 2) == pytest.approx(1.0, abs=1e-6)


def test_joint_marginalises_to_the_marginal():
    """int p(k_1, k_2) dk_2 = p(k_1): the closed forms are consistent."""
    w = toy.make_world(2, radius=6.0, sigma=1.0, means=(0.5,), kappas=(8.0,), seed=2)
    x = torch.arange(0.0, 32.0, 0.25, dtype=torch.float64)
    v, u = torch.meshgrid(x, x, indexing="ij")
    k2 = torch.stack([u, v], -1).reshape(-1, 2)  # (G, 2)
    for theta in (0.5, 1.3):
        k1 = toy.keypoints_at(w, theta)[0] + 0.4
        k = torch.stack([k1.expand_as(k2), k2], dim=-2)  # (G, 2, 2)
        integral = float(toy.joint_log_density(w, k).exp().sum() * 0.25 ** 2)
        want = float(toy.marginal_log_density(w, k[:1])[0, 0].exp())
        assert integral == pytest.approx(want, rel=1e-6)


def test_heatmaps_are_normalised_and_match_samples():
    w = toy.make_world(3, radius=8.0, sigma=1.0, means=(0.0, 2.5), kappas=(30.0, 10.0), weights=(0.6, 0.4))
    h = toy.log_heatmaps(w)
    assert h.shape == (3, 32, 32)
    torch.testing.assert_close(h.exp().sum((-1, -2)), torch.ones(3, dtype=torch.float64))
    # the unnormalised pixel-centre densities already sum to 1 (sigma = 1 px, well inside)
    r = torch.arange(32, dtype=torch.float64)
    v, u = torch.meshgrid(r, r, indexing="ij")
    pix = torch.stack([u, v], -1)[:, :, None, :].expand(32, 32, 3, 2)
    dens = toy.marginal_log_density(w, pix).exp().sum((0, 1))
    torch.testing.assert_close(dens, torch.ones(3, dtype=torch.float64), rtol=0, atol=1e-6)
    # each keypoint's mean position under the heatmap equals the mean of sampled keypoints
    n = 20000
    _, k = toy.sample_keypoints(w, n, generator=torch.Generator().manual_seed(2))
    P = h.exp()
    mean_u, mean_v = (P * u).sum((-1, -2)), (P * v).sum((-1, -2))
    tol = 5 * k.std(0) / math.sqrt(n)
    assert bool(((k.mean(0)[:, 0] - mean_u).abs() < tol[:, 0]).all())
    assert bool(((k.mean(0)[:, 1] - mean_v).abs() < tol[:, 1]).all())


def test_posterior_normalised_and_peaks_at_the_fit():
    w = toy.make_world(5, sigma=0.5, kappas=(0.0,))  # uniform prior: the posterior is the likelihood
    theta = toy.angle_grid(4096)
    theta0 = torch.tensor([0.4, -2.0], dtype=torch.float64)
    post = toy.posterior_log_density(w, toy.keypoints_at(w, theta0), theta)
    assert post.shape == (2, 4096)
    torch.testing.assert_close(post.exp().sum(-1) * 2 * math.pi / 4096, torch.ones(2, dtype=torch.float64))
    torch.testing.assert_close(theta[post.argmax(-1)], theta0, rtol=0, atol=2 * math.pi / 4096)
    # the width is sigma / rho: the posterior's circular variance matches a Gaussian of that std
    R = abs(circular_moment(post[0], theta))
    assert math.sqrt(-2 * math.log(R)) == pytest.approx(w.sigma / w.rho, rel=1e-3)


def test_law_of_total_probability(strong):
    """Eq. 1: averaging p(theta | k, I) over k ~ p(k | I) gives back p(theta | I)."""
    theta = grid_for(strong)
    n = 2000
    _, k = toy.sample_keypoints(strong, n, generator=torch.Generator().manual_seed(3))
    post = toy.posterior_log_density(strong, k, theta).exp()  # (n, m)
    z_each = (post * torch.exp(1j * theta)).sum(-1) * 2 * math.pi / theta.numel()  # (n,)
    z_prior = circular_moment(toy.pose_log_density(strong, theta), theta)
    z_mean = complex(z_each.mean())
    standard_error = math.sqrt(float((z_each - z_mean).abs().square().mean()) / n)
    assert abs(z_mean - z_prior) < 5 * standard_error
    # each posterior is far sharper than the prior: sigma / rho against 1 / sqrt(kappa)
    assert float(z_each.abs().min()) > 0.99 > abs(z_prior)


# -------------------------------------------------------------------------------- Eq. 3


def test_eq3_is_the_pose_distribution_blurred_by_rho2_over_sigma2(strong):
    theta = grid_for(strong)
    eq3 = toy.normalise_log_density(toy.joint_log_density(strong, toy.keypoints_at(strong, theta)))
    prior = toy.normalise_log_density(toy.pose_log_density(strong, theta))
    blurred = toy.blur_log_density(prior, strong.rho ** 2 / strong.sigma ** 2)
    torch.testing.assert_close(eq3.exp(), blurred.exp(), rtol=0, atol=1e-8)


def test_eq3_first_moment_is_the_product_of_mean_resultants():
    """A von Mises convolved with a von Mises: the characteristic functions multiply."""
    w = toy.make_world(4, radius=8.0, sigma=2.0, means=(0.7,), kappas=(12.0,))
    theta = grid_for(w)
    eq3 = toy.normalise_log_density(toy.joint_log_density(w, toy.keypoints_at(w, theta)))
    z = circular_moment(eq3, theta)
    kb = w.rho ** 2 / w.sigma ** 2
    assert abs(z) == pytest.approx(a1(12.0) * a1(kb), rel=1e-10)
    assert math.atan2(z.imag, z.real) == pytest.approx(0.7, abs=1e-10)


def test_eq3_tends_to_the_pose_distribution_and_the_constant():
    tvs = []
    for sigma in (2.0, 0.5, 0.1, 0.02):
        w = toy.make_world(6, sigma=sigma, means=(0.0, 2.0), kappas=(20.0, 60.0), weights=(0.5, 0.5),
                          image_size=48)
        theta = grid_for(w)
        log_eq3 = toy.joint_log_density(w, toy.keypoints_at(w, theta))
        log_prior = toy.pose_log_density(w, theta)
        tvs.append(float(toy.total_variation(toy.normalise_log_density(log_eq3), log_prior)))
    assert all(a > b for a, b in zip(tvs, tvs[1:])) and tvs[-1] < 1e-3
    # at sigma = 0.02 px the unnormalised ratio is the predicted constant, near the modes
    ratio = (log_eq3 - log_prior)[log_prior > log_prior.max() - 3]
    assert float((ratio - toy.eq3_log_constant(w)).abs().max()) < 1e-3


# -------------------------------------------------------------------- grids and scores


def test_angle_grid_and_normalisation():
    g = toy.angle_grid(6)
    torch.testing.assert_close(g[1:] - g[:-1], torch.full((5,), math.pi / 3, dtype=torch.float64))
    assert float(g[0]) == pytest.approx(-math.pi + math.pi / 6)
    f = toy.normalise_log_density(torch.tensor([[0.0, 1.0, -math.inf], [2.0, 2.0, 2.0]]))
    torch.testing.assert_close(f.exp().sum(-1) * 2 * math.pi / 3, torch.ones(2, dtype=torch.float32))
    with pytest.raises(ValueError, match="m"):
        toy.angle_grid(0)
    with pytest.raises(ValueError, match="zero mass"):
        toy.normalise_log_density(torch.full((4,), -math.inf))
    with pytest.raises(ValueError, match="NaN"):
        toy.normalise_log_density(torch.tensor([0.0, float("nan")]))
    with pytest.raises(ValueError, match="normalised"):
        toy.kl_divergence(torch.zeros(8), torch.zeros(8))


def test_tau_combine():
    lm = torch.tensor([[-1.0, -2.0, -6.0], [0.0, 0.0, -3.0]])
    torch.testing.assert_close(toy.tau_combine(lm, 1.0), torch.tensor([-9.0, -3.0]))
    torch.testing.assert_close(toy.tau_combine(lm, 3), torch.tensor([-3.0, -1.0]))
    sweep = toy.tau_combine(lm, torch.tensor([[1.0], [3.0]]))
    assert sweep.shape == (2, 2)
    torch.testing.assert_close(sweep[1], toy.tau_combine(lm, 3))
    with pytest.raises(ValueError, match="tau"):
        toy.tau_combine(lm, 0.0)


def test_expected_log_likelihood_is_minus_the_von_mises_entropy():
    theta = toy.angle_grid(2048)
    for kappa in (0.0, 2.0, 50.0):
        p = toy.von_mises_mixture_log_density(theta, [1.0], [kappa], [1.0])
        entropy = math.log(2 * math.pi * special.i0(kappa)) - kappa * a1(kappa)
        assert float(toy.expected_log_likelihood(p, p)) == pytest.approx(-entropy, abs=1e-10)


def test_kl_divergence_of_two_von_mises():
    theta = toy.angle_grid(2048)
    k1, k2 = 30.0, 4.0
    p = toy.von_mises_mixture_log_density(theta, [0.5], [k1], [1.0])
    q = toy.von_mises_mixture_log_density(theta, [0.5], [k2], [1.0])
    want = math.log(special.i0(k2) / special.i0(k1)) + (k1 - k2) * a1(k1)
    assert float(toy.kl_divergence(p, q)) == pytest.approx(want, abs=1e-10)
    assert float(toy.kl_divergence(p, p)) == pytest.approx(0.0, abs=1e-12)
    # E_p[log q] = -H(p) - KL(p || q)
    gap = toy.expected_log_likelihood(p, p) - toy.expected_log_likelihood(q, p)
    assert float(gap) == pytest.approx(want, abs=1e-10)


def test_total_variation():
    theta = toy.angle_grid(100)
    left = toy.normalise_log_density(torch.where(theta < 0, 0.0, -math.inf))
    right = toy.normalise_log_density(torch.where(theta >= 0, 0.0, -math.inf))
    assert float(toy.total_variation(left, right)) == pytest.approx(1.0)
    assert float(toy.total_variation(left, left)) == 0.0


def test_coverage_calibrated_over_and_underconfident():
    theta = toy.angle_grid(8192)
    kappa = 1e4  # std 0.01 rad: a von Mises this sharp is a Gaussian to high accuracy
    p = toy.von_mises_mixture_log_density(theta, [0.2], [kappa], [1.0])
    levels = torch.tensor([0.1, 0.5, 0.9, 0.99], dtype=torch.float64)
    torch.testing.assert_close(toy.coverage(p, p, levels), levels)
    for ratio in (0.25, 4.0):  # q's variance / p's variance
        q = toy.von_mises_mixture_log_density(theta, [0.2], [kappa / ratio], [1.0])
        got = toy.coverage(q, p, levels)
        z = torch.from_numpy(stats.norm.ppf((1 + levels.numpy()) / 2))
        want = torch.from_numpy(2 * stats.norm.cdf(z.numpy() * math.sqrt(ratio)) - 1)
        torch.testing.assert_close(got, want, rtol=0, atol=2e-3)
    both = toy.coverage(torch.stack([p, q]), p, levels)
    assert both.shape == (2, 4)
    with pytest.raises(ValueError, match="levels"):
        toy.coverage(p, p, torch.tensor([0.0]))


# ------------------------------------------------------------------ independent vs coupled


def approximations(world):
    theta = grid_for(world)
    exact = toy.normalise_log_density(toy.joint_log_density(world, toy.keypoints_at(world, theta)))
    lm = toy.marginal_log_density(world, toy.keypoints_at(world, theta))  # (m, N)
    indep = toy.normalise_log_density(toy.tau_combine(lm, 1.0))
    coupled = toy.normalise_log_density(toy.tau_combine(lm, world.n_keypoints))
    return exact, indep, coupled


def test_independent_is_overconfident_and_coupled_conservative_under_strong_coupling(strong):
    exact, indep, coupled = approximations(strong)
    levels = torch.linspace(0.05, 0.95, 19, dtype=torch.float64)
    assert float(toy.kl_divergence(exact, coupled)) < float(toy.kl_divergence(exact, indep))
    assert bool((toy.coverage(indep, exact, levels) < 0.5 * levels).all())
    assert bool((toy.coverage(coupled, exact, levels) >= levels - 1e-9).all())
    # the second mode keeps its weight under Eq. 6 and loses it under Eq. 4
    theta = grid_for(strong)
    second = torch.cos(theta - strong.means[1]) > 0
    mass = lambda f: float(torch.softmax(f, -1)[second].sum())  # noqa: E731
    assert mass(exact) == pytest.approx(0.35, abs=0.01) and mass(coupled) == pytest.approx(0.35, abs=0.01)
    assert mass(indep) < 0.1


def test_independent_is_right_and_coupled_underconfident_under_loose_coupling(loose):
    exact, indep, coupled = approximations(loose)
    levels = torch.linspace(0.05, 0.9, 18, dtype=torch.float64)
    assert float(toy.kl_divergence(exact, indep)) < 0.01 < float(toy.kl_divergence(exact, coupled))
    assert bool((toy.coverage(coupled, exact, levels) > levels + 0.05).all())
    torch.testing.assert_close(toy.coverage(indep, exact, levels), levels, rtol=0, atol=0.02)


def test_gaussian_tau_star_limits_and_errors():
    r = [4.0, 6.0, 8.0]
    assert toy.gaussian_tau_star(r, 0.0, 1.0) == pytest.approx(1.0)
    assert toy.gaussian_tau_star(r, 1e3, 1.0) == pytest.approx(3.0, rel=1e-6)
    taus = [toy.gaussian_tau_star(r, w, 1.0) for w in (0.01, 0.05, 0.1, 0.5)]
    assert all(a < b for a, b in zip(taus, taus[1:]))
    with pytest.raises(ValueError, match="radii"):
        toy.gaussian_tau_star([0.0, 1.0], 0.1, 1.0)
    with pytest.raises(ValueError, match="pose_std"):
        toy.gaussian_tau_star(r, -0.1, 1.0)
    with pytest.raises(ValueError, match="sigma"):
        toy.gaussian_tau_star(r, 0.1, 0.0)


@pytest.mark.parametrize("pose_std", [0.005, 0.03, 0.1])
def test_gaussian_tau_star_is_the_best_tau_in_the_gaussian_regime(pose_std):
    w = toy.make_world(6, radius=10.0, sigma=0.5, kappas=(1.0 / pose_std ** 2,), seed=4)
    theta = grid_for(w)
    exact = toy.normalise_log_density(toy.joint_log_density(w, toy.keypoints_at(w, theta)))
    lm = toy.marginal_log_density(w, toy.keypoints_at(w, theta))
    taus = torch.linspace(0.8, 6.5, 400, dtype=torch.float64)
    ll = toy.expected_log_likelihood(toy.normalise_log_density(toy.tau_combine(lm, taus[:, None])), exact)
    best = float(taus[ll.argmax()])
    assert best == pytest.approx(toy.gaussian_tau_star(w.radii, pose_std, w.sigma), rel=0.03)


def test_blur_log_density_validates():
    theta = toy.angle_grid(64)
    p = toy.normalise_log_density(-theta ** 2)
    torch.testing.assert_close(toy.blur_log_density(p, 0.0).exp(), torch.full((64,), 1 / (2 * math.pi),
                                                                              dtype=torch.float64))
    with pytest.raises(ValueError, match="kappa"):
        toy.blur_log_density(p, -1.0)


def test_quadrature_size():
    for w in (toy.make_world(3), toy.make_world(8, sigma=0.1, kappas=(1e4,))):
        m = toy.quadrature_size(w)
        assert m >= 256 and m % 64 == 0
        narrowest = min(w.sigma / w.rho, 1 / math.sqrt(w.n_keypoints * float(w.kappas.max())))
        assert 2 * math.pi / m <= narrowest / 3
