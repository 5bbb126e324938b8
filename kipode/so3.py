"""Rotations: the hierarchical HEALPix grid on SO(3), its nearest cell, distances, sampling.

The grid (Yershova et al. 2010, as used by IPDF and in the paper's section 3.3) splits a
rotation ``R`` into the direction of its z-axis, ``d = R[:, 2]``, a point on the sphere, and a
tilt ``psi`` about that axis. The sphere is cut into the ``12 * 4**s`` equal-area pixels of
HEALPix at ``nside = 2**s`` (NESTED ordering) and the tilt into ``6 * 2**s`` equal bins, so
recursion ``s`` has ``M = 72 * 8**s`` cells of equal volume ``pi**2 / M`` (the Haar measure
factorises into area on the sphere times tilt angle). The grid rotation of a cell is

    ``R = F(d_p) @ Rz(psi_j)``,  ``psi_j = (j + 1/2) * 2 pi / (6 * 2**s)``,

with ``d_p`` the pixel centre and ``F(d)`` a frame whose third column is ``d``. Euler angles
would make ``F`` twist wildly near the poles; instead each of the 12 base pixels gets one fixed
frame at its centre ``c`` (x-axis east, ``z x c``), carried to ``d`` by the smallest rotation
taking ``c`` to ``d`` (as SpyroPose does). Within a base pixel (at most ~48 degrees from its
centre) ``F`` is smooth, so children stay close to their parent.

Hierarchy: at nside ``2n`` the pixel ``p`` has children ``4p .. 4p+3`` (NESTED) and tilt bin
``j`` has children ``2j, 2j+1``. The flat index interleaves them so that the rotations
``8i .. 8i+7`` at recursion ``s+1`` are the children of rotation ``i`` at recursion ``s``:
``i = 6 * base_pixel + base_tilt`` at recursion 0, and child ``c = 4 * tilt_bit + pixel_digit``.

:func:`nearest` finds the geodesically nearest grid rotation in O(1) per query: healpy's
``vec2pix`` gives the pixel holding ``d``; for it and its 8 neighbours the best tilt is found in
closed form (the distance to ``F(d_q) Rz(psi)`` is unimodal in ``psi``); the best of these nine
candidates is the nearest grid rotation (checked against brute force in the tests).

Conversions come from roma (https://github.com/naver/roma) rather than being rewritten.
Quaternions follow roma's (and scipy's) convention: ``xyzw``, scalar last. Angles are radians.
"""

from __future__ import annotations

import functools
import math

import healpy as hp
import numpy as np
import roma
import torch

from kipode._checks import as_tensor, check_finite, check_shape, flatten_batch_dims, unflatten_batch_dims

__all__ = [
    "MAX_RECURSION",
    "grid_size",
    "check_recursion",
    "grid_recursion",
    "grid_spacing",
    "healpix_grid",
    "grid_rotations",
    "nearest",
    "parent",
    "children",
    "geodesic_distance",
    "random_rotations",
    "rotvec_to_rotmat",
    "rotmat_to_rotvec",
    "quat_to_rotmat",
    "rotmat_to_quat",
    "euler_to_rotmat",
    "rotmat_to_euler",
    "project_to_so3",
]

#: The deepest recursion :func:`healpix_grid` builds (72 * 8**6 = 18.9 M rotations, 1.4 GB in float64).
MAX_RECURSION = 6
_BASE_TILTS = 6  # tilt bins at recursion 0; 12 pixels x 6 tilts = 72 cells


def check_recursion(recursion, name: str = "recursion") -> int:
    """``recursion`` as an int after checking it is a HEALPix level in ``0..MAX_RECURSION``.

    Raises:
        TypeError: for a non-integer (a bool, a float, a string), naming ``name``.
        ValueError: for a level outside ``0..MAX_RECURSION``, naming ``name``.

    Example:
        >>> check_recursion(3)
        3
    """
    if isinstance(recursion, bool) or not isinstance(recursion, (int, np.integer)):
        raise TypeError(f"{name}: expected an int in 0..{MAX_RECURSION}, got {type(recursion).__name__}")
    if not 0 <= int(recursion) <= MAX_RECURSION:
        raise ValueError(f"{name}: must be in 0..{MAX_RECURSION}, got {recursion}")
    return int(recursion)


def grid_size(recursion: int) -> int:
    """The number of rotations of the HEALPix grid at ``recursion``: ``72 * 8**recursion``.

    Example:
        >>> [grid_size(s) for s in range(4)]
        [72, 576, 4608, 36864]
    """
    return 72 * 8 ** check_recursion(recursion)


def grid_spacing(recursion: int) -> float:
    """The grid's nominal spacing at ``recursion``, in radians: ``pi / (3 * 2**recursion)``.

    It is the tilt step ``2 pi / (6 * 2**s)``; the HEALPix pixel size (``healpy.nside2resol``)
    and the cube root of a cell's volume in the rotation-angle metric (``(8 pi**2 / M)**(1/3)``)
    agree with it to within 3 %. Guarantees (tested): every child lies within one spacing of its
    parent, and every rotation lies within one spacing of its nearest grid rotation.

    Example:
        >>> round(math.degrees(grid_spacing(3)), 2)
        7.5
    """
    return math.pi / (3 * 2 ** check_recursion(recursion))


# --------------------------------------------------------------------------- construction


@functools.cache
def _base_frames() -> tuple[np.ndarray, np.ndarray]:
    """Centres ``(12, 3)`` of the base pixels and one fixed frame ``(12, 3, 3)`` at each."""
    c = np.stack(hp.pix2vec(1, np.arange(12), nest=True), -1)  # (12, 3)
    east = np.cross(np.array([0.0, 0.0, 1.0]), c)  # no base centre lies on a pole
    east /= np.linalg.norm(east, axis=-1, keepdims=True)
    north = np.cross(c, east)
    return c, np.stack([east, north, c], -1)  # columns: x = east, y = north, z = c


def _frames(nside: int, pix: np.ndarray) -> np.ndarray:
    """``F(d_p)`` for NESTED pixels ``pix`` of ``nside``: the base frame carried to the pixel centre.

    Shape: ``pix (*,)`` -> ``(*, 3, 3)``, third column the pixel centre ``d_p``.
    """
    d = np.stack(hp.pix2vec(nside, pix, nest=True), -1)  # (*, 3)
    base = pix // (nside * nside)  # NESTED: the base pixel is the top digit
    centres, frames = _base_frames()
    c = centres[base]
    # Smallest rotation Q taking c to d (Rodrigues with w = c x d, |w| = sin, c.d = cos):
    # Q = I + [w]x + [w]x^2 / (1 + cos); never 1 + cos = 0 since d is within 50 deg of c.
    w = np.cross(c, d)
    cos = np.sum(c * d, -1)
    W = np.zeros((*w.shape[:-1], 3, 3))
    W[..., 0, 1], W[..., 0, 2], W[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    W = W - np.swapaxes(W, -1, -2)
    Q = np.eye(3) + W + (W @ W) / (1.0 + cos)[..., None, None]
    return Q @ frames[base]


def _rz(psi: np.ndarray) -> np.ndarray:
    """Rotations ``(*, 3, 3)`` by angles ``psi (*,)`` (radians) about the z-axis."""
    c, s = np.cos(psi), np.sin(psi)
    Rz = np.zeros((*np.shape(psi), 3, 3))
    Rz[..., 0, 0], Rz[..., 0, 1], Rz[..., 1, 0], Rz[..., 1, 1], Rz[..., 2, 2] = c, -s, s, c, 1.0
    return Rz


def _flat_index(pix: np.ndarray, tilt: np.ndarray, recursion: int) -> np.ndarray:
    """The hierarchical flat index of cell (NESTED pixel ``pix``, tilt bin ``tilt``) at ``recursion``."""
    s = recursion
    idx = (pix >> (2 * s)) * _BASE_TILTS + (tilt >> s)
    for k in range(s - 1, -1, -1):  # one octal digit per level: 4 * tilt bit + pixel digit
        idx = 8 * idx + 4 * ((tilt >> k) & 1) + ((pix >> (2 * k)) & 3)
    return idx


def _grid_numpy(recursion: int) -> np.ndarray:
    """The float64 grid ``(72 * 8**s, 3, 3)`` (cached as tensors by :func:`healpix_grid`)."""
    s = recursion
    nside, ntilt = 2**s, _BASE_TILTS * 2**s
    npix = 12 * nside * nside
    F = _frames(nside, np.arange(npix))  # (npix, 3, 3)
    Rz = _rz((np.arange(ntilt) + 0.5) * (2 * np.pi / ntilt))
    pix, tilt = np.meshgrid(np.arange(npix), np.arange(ntilt), indexing="ij")  # (npix, ntilt)
    order = _flat_index(pix.ravel(), tilt.ravel(), s)
    grid = np.empty((npix * ntilt, 3, 3))
    # R = F(d_p) @ Rz(psi_j) for all (npix, ntilt) pairs at once: a broadcast matmul (4x faster than
    # the equivalent einsum at recursion 5, and the same arithmetic as _cell_rotations)
    grid[order] = np.matmul(F[:, None], Rz[None]).reshape(-1, 3, 3)
    return grid


def _decode_index(index: np.ndarray, recursion: int) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`_flat_index`: (NESTED pixel, tilt bin) of flat indices at ``recursion``."""
    s = recursion
    top = index >> (3 * s)
    pix, tilt = top // _BASE_TILTS, top % _BASE_TILTS
    for k in range(s - 1, -1, -1):
        digit = (index >> (3 * k)) & 7
        pix = 4 * pix + (digit & 3)
        tilt = 2 * tilt + (digit >> 2)
    return pix, tilt


def _cell_rotations(recursion: int, index: np.ndarray) -> np.ndarray:
    """Float64 grid rotations ``(*, 3, 3)`` of flat indices ``index`` at ``recursion``, computed directly."""
    s = recursion
    nside, ntilt = 2**s, _BASE_TILTS * 2**s
    pix, tilt = _decode_index(index, s)
    return _frames(nside, pix) @ _rz((tilt + 0.5) * (2 * np.pi / ntilt))


def grid_rotations(recursion: int, index, *, dtype: torch.dtype | None = None) -> torch.Tensor:
    """The rotations of chosen cells of the grid at ``recursion``, without building the whole grid.

    ``grid_rotations(s, i)`` equals ``healpix_grid(s)[i]``; coarse-to-fine refinement uses it to
    reach deep levels (recursion 5 and more) for a few cells only.

    Args:
        recursion: the grid's recursion.
        index: integer tensor of flat cell indices ``(*,)`` in ``0 .. 72 * 8**s - 1``.
        dtype: float dtype of the result (default: torch's default dtype).

    Returns:
        Rotations ``(*, 3, 3)`` on the device of ``index``.

    Example:
        >>> i = torch.tensor([3, 4000])
        >>> bool(torch.allclose(grid_rotations(2, i), healpix_grid(2)[i]))
        True
    """
    s = check_recursion(recursion)
    index = as_tensor(index, "index")
    if index.is_floating_point() or index.dtype == torch.bool:
        raise TypeError(f"index: must be an integer tensor, got {index.dtype}")
    M = 72 * 8**s
    if index.numel() and (int(index.min()) < 0 or int(index.max()) >= M):
        raise ValueError(f"index: cells of recursion {s} are 0 .. {M - 1}, got {int(index.min())} .. "
                         f"{int(index.max())}")
    dtype = torch.get_default_dtype() if dtype is None else dtype
    R = _cell_rotations(s, index.detach().cpu().to(torch.int64).numpy())
    return torch.from_numpy(R).to(dtype=dtype, device=index.device)


@functools.lru_cache(maxsize=16)
def _grid_tensor(recursion: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    return torch.from_numpy(_grid_numpy(recursion)).to(dtype=dtype, device=device)


def healpix_grid(recursion: int, *, dtype: torch.dtype | None = None, device=None) -> torch.Tensor:
    """The equivolumetric, hierarchical HEALPix grid on SO(3) at ``recursion`` (cached).

    Args:
        recursion: ``s`` in ``0..MAX_RECURSION``; the grid has ``72 * 8**s`` rotations.
        dtype: float dtype of the result (default: torch's default dtype).
        device: device of the result (default: CPU).

    Returns:
        Rotation matrices ``(72 * 8**s, 3, 3)``; rotations ``8i .. 8i+7`` at ``s + 1`` are the
        children of rotation ``i`` at ``s``. The same cached tensor is returned on every call
        with the same arguments: do not modify it in place.

    Example:
        >>> G = healpix_grid(1)
        >>> tuple(G.shape), G.dtype
        ((576, 3, 3), torch.float32)
        >>> bool(torch.allclose(G @ G.transpose(-1, -2), torch.eye(3).expand(576, 3, 3), atol=1e-6))
        True
    """
    s = check_recursion(recursion)
    dtype = torch.get_default_dtype() if dtype is None else dtype
    if not dtype.is_floating_point:
        raise TypeError(f"dtype: must be a floating dtype, got {dtype}")
    device = torch.device("cpu") if device is None else torch.device(device)
    return _grid_tensor(s, dtype, device)


def parent(index, levels: int = 1) -> torch.Tensor:
    """The index of a grid cell's ancestor ``levels`` recursions up: ``index // 8**levels``.

    Example:
        >>> parent(torch.tensor([0, 7, 8, 100]))
        tensor([ 0,  0,  1, 12])
    """
    index = as_tensor(index, "index")
    if index.is_floating_point() or index.dtype == torch.bool:
        raise TypeError(f"index: must be an integer tensor, got {index.dtype}")
    return torch.div(index, 8**levels, rounding_mode="floor")


def children(index) -> torch.Tensor:
    """The indices ``8i .. 8i+7`` of the children at the next recursion, shape ``(*, 8)``.

    Example:
        >>> children(torch.tensor([0, 2]))
        tensor([[ 0,  1,  2,  3,  4,  5,  6,  7],
                [16, 17, 18, 19, 20, 21, 22, 23]])
    """
    index = as_tensor(index, "index")
    if index.is_floating_point() or index.dtype == torch.bool:
        raise TypeError(f"index: must be an integer tensor, got {index.dtype}")
    return 8 * index[..., None] + torch.arange(8, device=index.device)


# --------------------------------------------------------------------------- nearest cell


def _nearest_healpix(recursion: int, R: np.ndarray) -> np.ndarray:
    """Flat indices ``(B,)`` of the nearest grid rotations for float64 rotations ``R (B, 3, 3)``."""
    s = recursion
    nside, ntilt = 2**s, _BASE_TILTS * 2**s
    step = 2 * np.pi / ntilt
    d = R[:, :, 2]
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    pix = hp.vec2pix(nside, d[:, 0], d[:, 1], d[:, 2], nest=True)  # (B,)
    cand = np.concatenate([pix[None], hp.get_all_neighbours(nside, pix, nest=True)], 0)  # (9, B)
    cand = np.where(cand < 0, pix[None], cand)  # some pixels have only 7 neighbours (-1)
    F = _frames(nside, cand)  # (9, B, 3, 3)
    Mq = np.swapaxes(F, -1, -2) @ R[None]  # F^T R = Rz(psi) when R lies in this pixel's fibre
    a = Mq[..., 0, 0] + Mq[..., 1, 1]
    b = Mq[..., 1, 0] - Mq[..., 0, 1]
    # trace(Rz(psi)^T F^T R) = a cos(psi) + b sin(psi) + M22 peaks at psi* = atan2(b, a): the nearest
    # tilt bin centre (j + 1/2) * step to psi* is the best tilt for this pixel.
    psi_star = np.arctan2(b, a) % (2 * np.pi)
    tilt = np.floor(psi_star / step).astype(np.int64) % ntilt
    psi = (tilt + 0.5) * step
    score = a * np.cos(psi) + b * np.sin(psi) + Mq[..., 2, 2]  # 1 + 2 cos(angle)
    best = np.argmax(score, 0)  # (B,)
    cols = np.arange(R.shape[0])
    return _flat_index(cand[best, cols], tilt[best, cols], s)


def _nearest_brute(grid: torch.Tensor, R: torch.Tensor, chunk: int = 1 << 22) -> torch.Tensor:
    """Nearest rows of an arbitrary grid ``(M, 3, 3)`` for ``R (B, 3, 3)`` by exhaustive search, chunked.

    The geodesic distance is monotone in ``trace(G^T R) = sum(G * R)``: maximise that.
    """
    G = grid.reshape(-1, 9).to(R.dtype)
    Rf = R.reshape(-1, 9)
    B, M = Rf.shape[0], G.shape[0]
    best_score = torch.full((B,), -math.inf, dtype=R.dtype, device=R.device)
    best = torch.zeros(B, dtype=torch.long, device=R.device)
    bq = max(1, min(B, chunk // max(1, min(M, 1 << 16))))
    for q0 in range(0, B, bq):
        rq = Rf[q0:q0 + bq]
        bm = max(1, chunk // rq.shape[0])
        for m0 in range(0, M, bm):
            score, arg = (rq @ G[m0:m0 + bm].T).max(-1)  # (bq,)
            better = score > best_score[q0:q0 + bq]
            best_score[q0:q0 + bq] = torch.where(better, score, best_score[q0:q0 + bq])
            best[q0:q0 + bq] = torch.where(better, arg + m0, best[q0:q0 + bq])
    return best


def grid_recursion(grid: torch.Tensor) -> int | None:
    """The recursion ``s`` if ``grid`` ``(M, 3, 3)`` equals :func:`healpix_grid` ``(s)``, else ``None``.

    Example:
        >>> grid_recursion(healpix_grid(1)), grid_recursion(healpix_grid(1)[:10])
        (1, None)
    """
    M = grid.shape[0]
    for s in range(MAX_RECURSION + 1):
        if 72 * 8**s == M:
            ref = healpix_grid(s, dtype=grid.dtype, device=grid.device)
            return s if (grid is ref or torch.equal(grid, ref)) else None
    return None


def nearest(grid_or_recursion, R) -> torch.Tensor:
    """Index of the geodesically nearest grid rotation, for any batch of rotations.

    Args:
        grid_or_recursion: an int recursion (the HEALPix grid :func:`healpix_grid`), or a grid
            tensor ``(M, 3, 3)``. A tensor equal to a HEALPix grid uses the fast O(1) search;
            any other set of rotations is searched exhaustively (chunked).
        R: rotations ``(*, 3, 3)``.

    Returns:
        ``LongTensor (*,)`` of grid indices.

    Example:
        >>> G = healpix_grid(2)
        >>> nearest(2, G[[5, 1000]])
        tensor([   5, 1000])
        >>> int(nearest(G, torch.eye(3))) == int(nearest(2, torch.eye(3)))
        True
    """
    R = as_tensor(R, "R")
    if not R.is_floating_point():
        R = R.to(torch.get_default_dtype())
    check_shape(R, ("*", 3, 3), "R")
    check_finite(R, "R")
    flat, batch = flatten_batch_dims(R, end_dim=-3)
    if isinstance(grid_or_recursion, (int, np.integer)) and not isinstance(grid_or_recursion, bool):
        s, grid = check_recursion(grid_or_recursion, "grid_or_recursion"), None
    else:
        grid = as_tensor(grid_or_recursion, "grid_or_recursion")
        check_shape(grid, (None, 3, 3), "grid_or_recursion")
        if grid.shape[0] == 0:
            raise ValueError("grid_or_recursion: the grid is empty")
        s = grid_recursion(grid) if grid.is_floating_point() else None
    if flat.shape[0] == 0:
        return torch.zeros(batch, dtype=torch.long, device=R.device)
    if s is not None:
        Rn = flat.detach().cpu().to(torch.float64).numpy()
        # 9 candidate frames per query: chunk so the temporaries stay ~50 MB
        idx = np.concatenate([_nearest_healpix(s, Rn[i:i + (1 << 16)]) for i in range(0, len(Rn), 1 << 16)])
        idx = torch.from_numpy(idx).to(R.device)
    else:
        idx = _nearest_brute(grid.to(R.device), flat)
    return unflatten_batch_dims(idx, batch)


# --------------------------------------------------------------------------- distances, sampling


def geodesic_distance(R1, R2) -> torch.Tensor:
    """The rotation angle of ``R1^T R2``, in radians in ``[0, pi]`` (roma's ``rotmat_geodesic_distance``).

    Args:
        R1: rotations ``(*, 3, 3)``.
        R2: rotations ``(*, 3, 3)``, batch dims broadcast against ``R1``'s.

    Returns:
        Angles ``(*,)`` in radians.

    Example:
        >>> Rz = rotvec_to_rotmat(torch.tensor([0.0, 0.0, 0.5]))
        >>> round(float(geodesic_distance(torch.eye(3), Rz)), 6)
        0.5
    """
    R1 = as_tensor(R1, "R1")
    R2 = as_tensor(R2, "R2")
    check_shape(R1, ("*", 3, 3), "R1")
    check_shape(R2, ("*", 3, 3), "R2")
    dtype = torch.promote_types(R1.dtype, R2.dtype)
    if not dtype.is_floating_point:
        dtype = torch.get_default_dtype()
    R1, R2 = torch.broadcast_tensors(R1.to(dtype), R2.to(dtype))
    return roma.rotmat_geodesic_distance(R1, R2)


def random_rotations(n: int, *, generator: torch.Generator | np.random.Generator | None = None,
                     dtype: torch.dtype | None = None, device=None) -> torch.Tensor:
    """``n`` rotations drawn uniformly (from the Haar measure).

    With a ``torch.Generator`` (or none) the draw is roma's ``random_rotmat``. With a numpy
    ``Generator`` (the synthetic data's per-image generators) it is the normalised quaternion of
    four standard normal draws per rotation, ``rng.normal(size=(n, 4))`` read as ``wxyz``: uniform,
    since a 4-D standard normal is isotropic, and reproducible from the numpy stream alone.

    Args:
        n: how many.
        generator: optional ``torch.Generator`` or ``numpy.random.Generator`` for reproducible draws.
        dtype: float dtype (default: torch's default dtype).
        device: device (default: CPU, or the generator's device).

    Returns:
        Rotation matrices ``(n, 3, 3)``.

    Example:
        >>> R = random_rotations(4, generator=torch.Generator().manual_seed(0))
        >>> tuple(R.shape), bool(torch.allclose(torch.linalg.det(R), torch.ones(4)))
        ((4, 3, 3), True)
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
        raise ValueError(f"n: must be a non-negative int, got {n!r}")
    dtype = torch.get_default_dtype() if dtype is None else dtype
    if isinstance(generator, np.random.Generator):
        wxyz = torch.from_numpy(generator.normal(size=(int(n), 4)))  # (n, 4) float64
        return quat_to_rotmat(wxyz[:, [1, 2, 3, 0]]).to(dtype=dtype, device=device)  # roma reads xyzw
    if device is None and generator is not None:
        device = generator.device
    return roma.random_rotmat(int(n), dtype=dtype, device=device, generator=generator)


# --------------------------------------------------------------------------- conversions (roma)


def _float(x, name: str) -> torch.Tensor:
    x = as_tensor(x, name)
    return x if x.is_floating_point() else x.to(torch.get_default_dtype())


def rotvec_to_rotmat(rotvec) -> torch.Tensor:
    """Rotation vector (axis times angle in radians) ``(*, 3)`` to rotation matrix ``(*, 3, 3)``.

    Example:
        >>> rotvec_to_rotmat(torch.tensor([0.0, 0.0, math.pi / 2])).round(decimals=6)
        tensor([[ 0., -1.,  0.],
                [ 1.,  0.,  0.],
                [ 0.,  0.,  1.]])
    """
    rotvec = _float(rotvec, "rotvec")
    check_shape(rotvec, ("*", 3), "rotvec")
    return roma.rotvec_to_rotmat(rotvec)


def rotmat_to_rotvec(R) -> torch.Tensor:
    """Rotation matrix ``(*, 3, 3)`` to rotation vector ``(*, 3)`` (angle in ``[0, pi]``, radians)."""
    R = _float(R, "R")
    check_shape(R, ("*", 3, 3), "R")
    return roma.rotmat_to_rotvec(R)


def quat_to_rotmat(quat) -> torch.Tensor:
    """Unit quaternion ``(*, 4)``, ``xyzw`` (scalar last), to rotation matrix ``(*, 3, 3)``.

    The quaternion is normalised first.
    """
    quat = _float(quat, "quat")
    check_shape(quat, ("*", 4), "quat")
    return roma.unitquat_to_rotmat(roma.quat_normalize(quat))


def rotmat_to_quat(R) -> torch.Tensor:
    """Rotation matrix ``(*, 3, 3)`` to unit quaternion ``(*, 4)``, ``xyzw`` (scalar last).

    Example:
        >>> rotmat_to_quat(torch.eye(3))
        tensor([0., 0., 0., 1.])
    """
    R = _float(R, "R")
    check_shape(R, ("*", 3, 3), "R")
    return roma.rotmat_to_unitquat(R)


def euler_to_rotmat(convention: str, angles, degrees: bool = False) -> torch.Tensor:
    """Euler angles ``(*, k)`` to rotation matrices ``(*, 3, 3)`` (roma's ``euler_to_rotmat``).

    Args:
        convention: axes, e.g. ``"xyz"`` (lower case: extrinsic) or ``"ZYZ"`` (upper case: intrinsic).
        angles: ``(*, len(convention))``, radians unless ``degrees``.
        degrees: angles in degrees.
    """
    angles = _float(angles, "angles")
    check_shape(angles, ("*", len(convention)), "angles")
    return roma.euler_to_rotmat(convention, angles, degrees=degrees)


def rotmat_to_euler(convention: str, R, degrees: bool = False) -> torch.Tensor:
    """Rotation matrices ``(*, 3, 3)`` to Euler angles ``(*, 3)`` (roma's ``rotmat_to_euler``)."""
    R = _float(R, "R")
    check_shape(R, ("*", 3, 3), "R")
    return roma.rotmat_to_euler(convention, R, degrees=degrees)


def project_to_so3(M) -> torch.Tensor:
    """The rotation nearest (Frobenius) to each matrix ``(*, 3, 3)`` (roma's ``special_procrustes``)."""
    M = _float(M, "M")
    check_shape(M, ("*", 3, 3), "M")
    return roma.special_procrustes(M)
