import math

import healpy as hp
import numpy as np
import pytest
import torch

from kipode import ShapeError, so3
from tests.helpers import BATCH_SHAPES, FLOAT_DTYPES, one_thread  # noqa: F401  (autouse: one intra-op thread)

GEN = lambda seed: torch.Generator().manual_seed(seed)  # noqa: E731


@pytest.mark.parametrize("s, count", [(0, 72), (1, 576), (2, 4608), (3, 36864)])
def test_grid_counts(s, count):
    assert so3.grid_size(s) == count
    assert so3.healpix_grid(s).shape == (count, 3, 3)


@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_grid_is_proper_rotations_and_cached(dtype):
    for s in range(4):
        G = so3.healpix_grid(s, dtype=dtype)
        assert G.dtype == dtype
        eye = torch.eye(3, dtype=dtype).expand_as(G)
        tol = 1e-5 if dtype == torch.float32 else 1e-12
        torch.testing.assert_close(G @ G.transpose(-1, -2), eye, atol=tol, rtol=0)
        torch.testing.assert_close(torch.linalg.det(G), torch.ones(len(G), dtype=dtype), atol=tol, rtol=0)
    assert so3.healpix_grid(2, dtype=dtype) is so3.healpix_grid(2, dtype=dtype)


def test_grid_rotations_are_distinct():
    G = so3.healpix_grid(1, dtype=torch.float64)
    d = so3.geodesic_distance(G[:, None], G[None])  # (576, 576)
    d.fill_diagonal_(math.inf)
    assert float(d.min()) > 0.3 * so3.grid_spacing(1)


@pytest.mark.parametrize("s", [0, 1, 2, 3])
def test_children_are_close_and_nested(s):
    """Rotations 8i..8i+7 at s+1 lie within one spacing of rotation i at s, in its HEALPix pixel."""
    G = so3.healpix_grid(s, dtype=torch.float64)
    Gc = so3.healpix_grid(s + 1, dtype=torch.float64).reshape(-1, 8, 3, 3)
    d = so3.geodesic_distance(G[:, None], Gc)
    assert float(d.max()) < so3.grid_spacing(s)
    assert float(d.max()) > 0.25 * so3.grid_spacing(s)  # the children really are other rotations
    # the children's z-axes lie in the parent's pixel (NESTED: pixel p has children 4p..4p+3)
    nside = 2**s
    zp = G[:, :, 2].numpy()
    zc = Gc[..., :, 2].reshape(-1, 3).numpy()
    pp = hp.vec2pix(nside, *zp.T, nest=True)
    pc = hp.vec2pix(nside, *zc.T, nest=True).reshape(-1, 8)
    assert (pc == pp[:, None]).all()


def test_parent_children_round_trip():
    i = torch.arange(576)
    assert torch.equal(so3.parent(so3.children(i)), i[:, None].expand(576, 8))
    assert torch.equal(so3.parent(so3.children(so3.children(i)).reshape(576, -1), levels=2),
                       i[:, None].expand(576, 64))


def _haar_and_euler():
    Rm = so3.random_rotations(200_000, generator=GEN(0), dtype=torch.float64)
    a = (torch.arange(48, dtype=torch.float64) + 0.5) * (2 * math.pi / 48)
    b = (torch.arange(16, dtype=torch.float64) + 0.5) * (math.pi / 16)
    A, B, C = torch.meshgrid(a, b, a, indexing="ij")  # an Euler grid as big as recursion 3
    E = so3.euler_to_rotmat("ZYZ", torch.stack([A, B, C], -1).reshape(-1, 3))
    return Rm, E


SMOOTH = {
    "exp": lambda R: torch.exp(R[..., 0, 0] + R[..., 1, 2] - 0.5 * R[..., 2, 1]),
    "z4": lambda R: R[..., 2, 2] ** 4,
    "trace2": lambda R: R.diagonal(dim1=-2, dim2=-1).sum(-1) ** 2,
}


def test_equal_volumes_integrate_smooth_functions():
    """Grid means match Haar integrals (Monte Carlo); an Euler grid of the same size misses."""
    Rm, E = _haar_and_euler()
    G = so3.healpix_grid(3, dtype=torch.float64)
    assert E.shape == G.shape
    for name, f in SMOOTH.items():
        haar = float(f(Rm).mean())
        assert abs(float(f(G).mean()) / haar - 1) < 0.01, name
        assert abs(float(f(E).mean()) / haar - 1) > 0.03, name
    # two exact Haar moments: E[R_22^4] = 1/5, E[trace^2] = 1
    assert abs(float(SMOOTH["z4"](G).mean()) - 0.2) < 0.002
    assert abs(float(SMOOTH["trace2"](G).mean()) - 1.0) < 0.01


@pytest.mark.parametrize("s", [0, 1, 2, 3])
def test_nearest_is_exact_against_brute_force(s):
    G = so3.healpix_grid(s, dtype=torch.float64)
    g = GEN(10 + s)
    n = 3000 if s < 3 else 1500
    R = so3.random_rotations(n, generator=g, dtype=torch.float64)
    # and rotations near cell boundaries: grid rotations moved by up to one spacing
    rv = torch.randn(n, 3, generator=g, dtype=torch.float64)
    rv = rv / rv.norm(dim=-1, keepdim=True) * so3.grid_spacing(s) * torch.rand(n, 1, generator=g,
                                                                                   dtype=torch.float64)
    R = torch.cat([R, G[torch.randint(len(G), (n,), generator=g)] @ so3.rotvec_to_rotmat(rv)])
    fast = so3.nearest(s, R)
    brute = so3._nearest_brute(G, R)
    d_fast = so3.geodesic_distance(G[fast], R)
    d_brute = so3.geodesic_distance(G[brute], R)
    torch.testing.assert_close(d_fast, d_brute, atol=1e-12, rtol=0)
    assert float((fast != brute).double().mean()) < 1e-3  # only exact ties may differ
    # every rotation lies within one spacing of its nearest grid rotation
    assert float(d_brute.max()) < so3.grid_spacing(s)


def test_nearest_of_grid_rotations_is_themselves():
    G = so3.healpix_grid(2)
    assert torch.equal(so3.nearest(2, G), torch.arange(len(G)))


@pytest.mark.parametrize("batch", BATCH_SHAPES)
@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_nearest_batch_shapes_and_grid_argument(batch, dtype):
    R = so3.random_rotations(int(np.prod(batch)), generator=GEN(3), dtype=dtype).reshape(*batch, 3, 3)
    idx = so3.nearest(1, R)
    assert idx.shape == batch and idx.dtype == torch.long
    assert torch.equal(so3.nearest(so3.healpix_grid(1, dtype=dtype), R), idx)  # the grid tensor itself
    # an arbitrary set of rotations: exhaustive search
    sub = so3.healpix_grid(1, dtype=dtype)[::5]
    j = so3.nearest(sub, R)
    assert j.shape == batch
    d_all = so3.geodesic_distance(R[..., None, :, :], sub)  # (*batch, M)
    assert d_all.shape == (*batch, len(sub))
    torch.testing.assert_close(so3.geodesic_distance(sub[j], R), d_all.min(-1).values)


def test_nearest_rejects_bad_input():
    with pytest.raises(ShapeError, match="R"):
        so3.nearest(1, torch.zeros(4, 3))
    with pytest.raises(ValueError, match="R: must be finite"):
        so3.nearest(1, torch.full((3, 3), float("nan")))
    with pytest.raises(ValueError, match="grid_or_recursion"):
        so3.nearest(9, torch.eye(3))
    with pytest.raises(ShapeError, match="grid_or_recursion"):
        so3.nearest(torch.zeros(5, 9), torch.eye(3))


def test_recursion_is_validated():
    with pytest.raises(ValueError, match="recursion"):
        so3.healpix_grid(-1)
    with pytest.raises(ValueError, match=r"0\.\.6"):
        so3.healpix_grid(so3.MAX_RECURSION + 1)
    with pytest.raises(TypeError, match="recursion"):
        so3.healpix_grid(1.0)
    with pytest.raises(TypeError, match="dtype"):
        so3.healpix_grid(1, dtype=torch.int64)


def test_grid_spacing_matches_cell_size():
    for s in range(5):
        M = so3.grid_size(s)
        cube_root = (8 * math.pi**2 / M) ** (1 / 3)  # cell volume in the rotation-angle metric
        assert abs(so3.grid_spacing(s) / cube_root - 1) < 0.03
        assert abs(so3.grid_spacing(s) / hp.nside2resol(2**s) - 1) < 0.03
    assert so3.grid_spacing(3) == pytest.approx(math.pi / 24)


@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_geodesic_distance_known_angles(dtype):
    angles = torch.tensor([0.0, 0.1, 1.0, 3.0], dtype=dtype)
    axis = torch.nn.functional.normalize(torch.tensor([1.0, -2.0, 0.5], dtype=dtype), dim=0)
    Ra = so3.rotvec_to_rotmat(angles[:, None] * axis)
    B = so3.random_rotations(1, generator=GEN(1), dtype=dtype)[0]
    d = so3.geodesic_distance(B, B @ Ra)  # broadcast (3, 3) against (4, 3, 3); left-invariant
    assert d.shape == (4,) and d.dtype == dtype
    torch.testing.assert_close(d, angles, atol=1e-3 if dtype == torch.float32 else 1e-7, rtol=0)
    torch.testing.assert_close(so3.geodesic_distance(B @ Ra, B), d)
    with pytest.raises(ShapeError, match="R2"):
        so3.geodesic_distance(torch.eye(3), torch.zeros(3))


def test_random_rotations_are_haar_and_reproducible():
    R = so3.random_rotations(100_000, generator=GEN(5), dtype=torch.float64)
    assert R.shape == (100_000, 3, 3)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(len(R), dtype=torch.float64))
    # Haar moments: E[R] = 0, E[R_ij^2] = 1/3, E[trace^2] = 1
    assert float(R.mean(0).abs().max()) < 0.01
    assert float((R**2).mean(0).sub(1 / 3).abs().max()) < 0.01
    assert abs(float(SMOOTH["trace2"](R).mean()) - 1.0) < 0.02
    assert torch.equal(so3.random_rotations(3, generator=GEN(5)), so3.random_rotations(3, generator=GEN(5)))
    assert so3.random_rotations(2).dtype == torch.get_default_dtype()
    with pytest.raises(ValueError, match="n"):
        so3.random_rotations(-1)


@pytest.mark.parametrize("batch", BATCH_SHAPES)
def test_conversion_round_trips(batch):
    n = int(np.prod(batch))
    R = so3.random_rotations(n, generator=GEN(7), dtype=torch.float64).reshape(*batch, 3, 3)
    torch.testing.assert_close(so3.rotvec_to_rotmat(so3.rotmat_to_rotvec(R)), R)
    q = so3.rotmat_to_quat(R)
    assert q.shape == (*batch, 4)
    torch.testing.assert_close(so3.quat_to_rotmat(q), R)
    torch.testing.assert_close(so3.euler_to_rotmat("ZYZ", so3.rotmat_to_euler("ZYZ", R)), R)
    noisy = R + 1e-3 * torch.randn(R.shape, generator=GEN(8), dtype=torch.float64)
    torch.testing.assert_close(so3.project_to_so3(noisy), R, atol=5e-3, rtol=0)


def test_quaternion_convention_is_xyzw():
    torch.testing.assert_close(so3.rotmat_to_quat(torch.eye(3)), torch.tensor([0.0, 0.0, 0.0, 1.0]))
    half_turn_z = so3.quat_to_rotmat(torch.tensor([0.0, 0.0, 1.0, 0.0]))
    torch.testing.assert_close(half_turn_z, torch.diag(torch.tensor([-1.0, -1.0, 1.0])), atol=1e-6, rtol=0)
    with pytest.raises(ShapeError, match="quat"):
        so3.quat_to_rotmat(torch.zeros(3))


def test_random_rotations_from_a_numpy_generator():
    """The synthetic data draws its poses from numpy generators: proper rotations, uniform, four
    normal draws each (so the rest of an image's stream does not depend on how they are converted)."""
    import numpy as np

    from kipode.so3 import random_rotations

    rng = np.random.default_rng(0)
    R = random_rotations(20000, generator=rng, dtype=torch.float64)
    assert R.shape == (20000, 3, 3) and R.dtype == torch.float64
    torch.testing.assert_close(R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand_as(R))
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(20000, dtype=torch.float64))
    assert float(R.mean(0).abs().max()) < 0.02  # E[R] = 0 under the Haar measure
    rng_a, rng_b = np.random.default_rng(1), np.random.default_rng(1)
    random_rotations(3, generator=rng_a)
    rng_b.normal(size=(3, 4))
    assert rng_a.random() == rng_b.random()
