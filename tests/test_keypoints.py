"""Tests of kipode.keypoints: furthest point sampling on a mesh's surface."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from kipode.keypoints import farthest_point_sampling, sample_surface
from kipode.objects import OBJECT_NAMES, make_object


def _on_surface(mesh: trimesh.Trimesh, p: np.ndarray, tol: float = 1e-7) -> np.ndarray:
    """For each point, whether some triangle holds it (in its plane, barycentrics in [0, 1])."""
    tri = np.asarray(mesh.triangles)  # (F, 3, 3)
    a, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    n = np.cross(e1, e2)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    d = p[:, None] - a[None]  # (P, F, 3)
    off_plane = np.abs((d * n).sum(-1))
    # Barycentrics by the 2 x 2 normal equations of d = s e1 + t e2.
    g11, g12, g22 = (e1 * e1).sum(-1), (e1 * e2).sum(-1), (e2 * e2).sum(-1)
    r1, r2 = (d * e1).sum(-1), (d * e2).sum(-1)
    det = g11 * g22 - g12 * g12
    s = (g22 * r1 - g12 * r2) / det
    t = (g11 * r2 - g12 * r1) / det
    inside = (s >= -1e-6) & (t >= -1e-6) & (s + t <= 1 + 1e-6)
    return ((off_plane < tol) & inside).any(1)


def _min_pairwise(p: np.ndarray) -> float:
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)
    return float(d[~np.eye(len(p), dtype=bool)].min())


@pytest.mark.parametrize("name", OBJECT_NAMES)
def test_shape_dtype_on_surface(name):
    mesh = make_object(name).mesh
    kp = farthest_point_sampling(mesh, n=16, seed=0)
    assert kp.shape == (16, 3) and kp.dtype == torch.float32
    assert _on_surface(mesh, kp.double().numpy()).all()
    # ... and they are members of the seeded surface sample they were chosen from.
    pool = sample_surface(mesh, 16 * 200, seed=0)
    assert (np.abs(pool[None] - kp.double().numpy()[:, None]).max(-1) < 1e-6).any(1).all()


def test_deterministic_for_a_seed():
    mesh = make_object("clamp").mesh
    a = farthest_point_sampling(mesh, 16, seed=3)
    assert torch.equal(a, farthest_point_sampling(mesh, 16, seed=3))
    assert not torch.equal(a, farthest_point_sampling(mesh, 16, seed=4))


def test_sphere_gives_antipodes_and_an_octahedron():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.1)
    two = farthest_point_sampling(sphere, 2, seed=0).double().numpy()
    assert np.linalg.norm(two[0] - two[1]) == pytest.approx(0.2, rel=0.01)
    six = farthest_point_sampling(sphere, 6, seed=0, oversample=1000).double().numpy()
    # Greedy furthest point sampling of 6 points on a sphere gives an octahedron: 3 antipodal pairs
    # (distance 2 r) and 12 edges of length r sqrt 2 (up to near-ties and the sample's spacing).
    d = np.sort(np.linalg.norm(six[:, None] - six[None], axis=-1)[np.triu_indices(6, 1)])
    assert np.allclose(d[-3:], 0.2, rtol=0.01)
    assert np.allclose(d[:-3], 0.1 * np.sqrt(2), rtol=0.1)


def test_spread_beats_random_surface_points():
    mesh = make_object("mug").mesh
    kp = farthest_point_sampling(mesh, 16, seed=0).double().numpy()
    rnd = [_min_pairwise(sample_surface(mesh, 16, seed=s)) for s in range(20)]
    assert _min_pairwise(kp) > max(rnd)


def test_sample_surface_is_area_uniform():
    # One big and one small triangle: points fall into each by its share of the area.
    v = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0.9, 1, 0]]
    mesh = trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], process=False)
    pts = sample_surface(mesh, 20000, seed=0)
    share_small = mesh.area_faces[1] / mesh.area
    # Triangle 1 = (0,0)-(1,1)-(0.9,1): the points with y > x.
    in_small = pts[:, 1] > pts[:, 0]
    assert in_small.mean() == pytest.approx(share_small, abs=0.01)


def test_errors():
    mesh = make_object("can").mesh
    with pytest.raises(ValueError, match="n"):
        farthest_point_sampling(mesh, 0)
    with pytest.raises(ValueError, match="mesh"):
        farthest_point_sampling("not a mesh", 4)
    with pytest.raises(ValueError, match="oversample"):
        farthest_point_sampling(mesh, 4, oversample=0)
