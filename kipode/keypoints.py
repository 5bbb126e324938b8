"""Object keypoints by furthest point sampling on the surface (the paper's Sec. 4, N = 16).

The scheme: draw a dense, area-uniform sample of surface points (``oversample`` per keypoint,
from a seeded generator), start from the sample point furthest from the surface's centroid,
then repeatedly add the sample point whose distance to the chosen set is largest. The result
spreads the N keypoints over the whole surface and depends only on the mesh and the seed.

Example:
    >>> from kipode.objects import make_object
    >>> kp = farthest_point_sampling(make_object("box").mesh, n=16, seed=0)
    >>> kp.shape, kp.dtype
    (torch.Size([16, 3]), torch.float32)
"""

from __future__ import annotations

import numpy as np
import torch
import trimesh

from kipode.objects import default_objects

__all__ = ["farthest_point_sampling", "sample_surface", "object_keypoints", "default_keypoints"]


def sample_surface(mesh: trimesh.Trimesh, count: int, seed: int = 0) -> np.ndarray:
    """``count`` points drawn uniformly by area from the mesh's surface, reproducible from ``seed``.

    Returns:
        ``(count, 3)`` float64 points in the mesh's units (metres for kipode's meshes).
    """
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError("mesh: must be a trimesh.Trimesh with at least one face")
    if not isinstance(count, int) or count < 1:
        raise ValueError(f"count: must be a positive int, got {count!r}")
    rng = np.random.default_rng(seed)
    tri = np.asarray(mesh.triangles, dtype=np.float64)  # (F, 3, 3)
    area = np.asarray(mesh.area_faces, dtype=np.float64)
    if not np.isfinite(area).all() or area.sum() <= 0:
        raise ValueError("mesh: has no surface area (all faces degenerate) or non-finite vertices")
    face = rng.choice(len(tri), size=count, p=area / area.sum())
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    # Uniform barycentrics on a triangle: (1 - sqrt r1, sqrt r1 (1 - r2), sqrt r1 r2).
    w = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    return (tri[face] * w[:, :, None]).sum(1)


def farthest_point_sampling(mesh: trimesh.Trimesh, n: int = 16, seed: int = 0, *,
                            oversample: int = 200) -> torch.Tensor:
    """N keypoints spread over the mesh's surface by furthest point sampling.

    Args:
        mesh: the object's mesh (metres).
        n: number of keypoints (the paper uses 16).
        seed: seed of the surface sample; the same mesh and seed give the same keypoints.
        oversample: surface points drawn per keypoint (the candidates).

    Returns:
        ``(n, 3)`` float32 tensor of keypoints in the object frame, metres; each lies on the surface.

    Example:
        >>> from kipode.objects import make_object
        >>> m = make_object("can").mesh
        >>> bool((farthest_point_sampling(m, 8, seed=1) == farthest_point_sampling(m, 8, seed=1)).all())
        True
    """
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"n: must be a positive int (the number of keypoints), got {n!r}")
    if not isinstance(oversample, int) or oversample < 1:
        raise ValueError(f"oversample: must be a positive int, got {oversample!r}")
    pts = sample_surface(mesh, max(n * oversample, 1000), seed=seed)
    chosen = np.empty(n, dtype=np.int64)
    chosen[0] = np.argmax(np.linalg.norm(pts - pts.mean(0), axis=1))
    dist = np.linalg.norm(pts - pts[chosen[0]], axis=1)
    for i in range(1, n):
        chosen[i] = np.argmax(dist)
        dist = np.minimum(dist, np.linalg.norm(pts - pts[chosen[i]], axis=1))
    return torch.from_numpy(pts[chosen].astype(np.float32))


def object_keypoints(objects, n: int = 16, seed: int = 0) -> dict[int, torch.Tensor]:
    """Furthest-point-sampled keypoints of objects: ``{obj_id: (n, 3) float32}``, metres.

    Args:
        objects: anything with ``obj_id`` and ``mesh`` attributes (an ``ObjectModel``, a dataset's
            own object).
        n: keypoints per object (the paper: 16).
        seed: seed of the surface sample (the shipped models: 0).

    Returns:
        ``{obj_id: (n, 3)}`` float32 tensors in each object's frame, in ``objects``' order.
    """
    return {int(o.obj_id): farthest_point_sampling(o.mesh, n=n, seed=seed) for o in objects}


def default_keypoints(n: int = 16, seed: int = 0) -> dict[int, torch.Tensor]:
    """The procedural objects' keypoints: ``{obj_id: (n, 3) float32}`` (see :func:`object_keypoints`).

    Example:
        >>> kp = default_keypoints()
        >>> sorted(kp), tuple(kp[1].shape), kp[1].dtype
        ([1, 2, 3, 4, 5], (16, 3), torch.float32)
    """
    return object_keypoints(default_objects(), n=n, seed=seed)
