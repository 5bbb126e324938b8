"""Ideal-network heatmaps: what a perfect keypoint network would output, for references and tests.

Where no trained model is at hand (quick mode, smoke runs) or where the question is what the
method could do with perfect heatmaps, these stand in for the network:

* :func:`oracle_log_heatmaps`: a Gaussian of ``sigma`` pixels at each true projected keypoint,
  exactly the training target (:func:`kipode.data.crops.gaussian_log_heatmaps`) in log form;
* :func:`symmetric_oracle_log_heatmaps`: a network honest about an object's symmetries, the equal
  mixture over the symmetries of the Gaussians at the moved keypoints (the paper's Fig. 1);
* :func:`symmetric_oracle_distribution`: the exact rotation distribution behind those heatmaps,
  the mixture over the symmetries of the products of their Gaussians (Eq. 4 is exact within each
  symmetric pose, not across them), to score approximations against on the same grid;
* :func:`symmetry_mixtures`: the symmetries the command line's symmetric oracle mixes over;
* the *pose-uncertain* oracle, an exact answer in 3-D: :class:`TangentGaussian` is a rotation law
  known exactly (a Gaussian of ``deg`` degrees in the tangent space at a centre),
  :func:`pose_uncertain_log_heatmaps` the exact keypoint marginals of that law (sampled densely and
  accumulated, with a small pixel blur), and :func:`pose_uncertain_oracle` turns evaluation cases
  into such cases, with the law of each, whose :meth:`TangentGaussian.distribution` is the exact
  rotation distribution on the grid that every approximation can be scored against
  (:func:`kipode.compare.compare_approximations`).

The pose-uncertain oracle's scheme. The law is ``R = C exp([w])``, ``w ~ N(0, sigma^2 I_3)``
(radians, ``sigma = deg`` in radians, ``exp`` of a rotation vector in the object frame). Its
centre is drawn from the same noise around the true rotation, ``C = R_true exp([w0])``, so that
``R_true = C exp([-w0])`` is itself a draw from the law: the exact answer is calibrated by
construction. The heatmap of keypoint ``i`` is the distribution of its projection
``proj(R K_i + t)`` at the true position ``t``: ``samples`` draws of ``R`` are projected and each
adds a Gaussian of ``blur`` pixels at its projection (kipode's one Gaussian rule,
:func:`kipode.data.crops.gaussian_log_heatmaps`; the mixture is computed through a histogram of
the projections on a grid of quarter pixels, splatted bilinearly, times the Gaussians of its bin
centres), normalised in log space. As ``deg -> 0`` it becomes :func:`oracle_log_heatmaps` with
``sigma = blur``; the blur, small beside the law's spread in pixels, is what keeps the sampled
heatmaps smooth (it widens them a little: a larger blur makes the product of the marginals less
overconfident than the law's ``2N/3``).

Every heatmap is a normalised log-softmax over the crop's pixels (``[..., i, v, u]``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np
import torch

from kipode._checks import as_tensor, check_finite, check_shape, flatten_batch_dims, unflatten_batch_dims
from kipode.camera import project, transform_points
from kipode.data.crops import gaussian_log_heatmaps
from kipode.distribution import RotationDistribution
from kipode.likelihood import grid_log_likelihood
from kipode.metrics import EvalCase
from kipode.so3 import (
    check_recursion,
    children,
    geodesic_distance,
    grid_rotations,
    grid_size,
    grid_spacing,
    healpix_grid,
    random_rotations,
    rotvec_to_rotmat,
)

__all__ = ["centred_cases", "oracle_log_heatmaps", "symmetric_oracle_log_heatmaps", "symmetry_mixtures",
           "symmetric_oracle_distribution",
           "ORACLE_TURNS", "TangentGaussian", "pose_uncertainty", "pose_uncertain_log_heatmaps",
           "pose_uncertain_oracle", "MAX_POSE_NOISE_DEG"]

#: Turns about a continuous symmetry axis in the symmetric oracle's mixture: 2 degree steps keep
#: its ellipses smooth (neighbouring Gaussians < 1 px apart on a 64 px crop).
ORACLE_TURNS = 180


def oracle_log_heatmaps(keypoints_2d, size: int, sigma: float = 1.0) -> torch.Tensor:
    """Log-heatmaps of a perfect network: a Gaussian of width ``sigma`` at each true keypoint.

    ``log p(k_i = (u, v))`` is a log-softmax over the ``size x size`` pixels of
    ``-|(u, v) - k_i|^2 / (2 sigma^2)``, so every channel is normalised and finite everywhere
    (a keypoint outside the crop still gives a valid, off-centre heatmap). This is the
    training target (:func:`kipode.data.crops.gaussian_log_heatmaps`; sigma = 1 px in section 3.2),
    used where no trained model is at hand: the explorer's quick mode, smoke runs, and an "ideal
    network" reference.

    Args:
        keypoints_2d: projected keypoints in crop pixels ``(u, v)``, shape ``(*, N, 2)``.
        size: the crop side ``r`` in pixels.
        sigma: the Gaussian's standard deviation in pixels, positive.

    Returns:
        ``(*, N, r, r)`` log-heatmaps (``[..., i, v, u]``) in the dtype of ``keypoints_2d``
        (float32 for integer input).

    Example:
        >>> h = oracle_log_heatmaps(torch.tensor([[3.0, 5.0]]), size=8)
        >>> h.shape, tuple(int(i) for i in divmod(int(h[0].argmax()), 8))
        (torch.Size([1, 8, 8]), (5, 3))
        >>> round(float(h.exp().sum()), 4)
        1.0
    """
    kp = as_tensor(keypoints_2d, "keypoints_2d")
    if not kp.is_floating_point():
        kp = kp.to(torch.get_default_dtype())
    check_shape(kp, ("*", None, 2), "keypoints_2d")
    check_finite(kp, "keypoints_2d")
    return gaussian_log_heatmaps(kp, size, sigma)  # (*, N, r, r): the training targets' Gaussian, in logs


def _symmetric_pose(keypoints, R, t, symmetries, centre):
    """The checked inputs of the symmetric oracle: keypoints ``(N, 3)``, ``R`` ``(3, 3)``, ``t`` ``(3,)``,
    symmetries ``(S, 3, 3)`` (at least one) and the axes' centre ``(3,)``, all in the keypoints' dtype."""
    kp = as_tensor(keypoints, "keypoints")
    if not kp.is_floating_point():
        kp = kp.to(torch.get_default_dtype())
    check_shape(kp, (None, 3), "keypoints")
    check_finite(kp, "keypoints")
    Rm = as_tensor(R, "R", dtype=kp.dtype)
    check_shape(Rm, (3, 3), "R")
    tv = as_tensor(t, "t", dtype=kp.dtype)
    check_shape(tv, (3,), "t")
    S = as_tensor(symmetries, "symmetries", dtype=kp.dtype)
    check_shape(S, (None, 3, 3), "symmetries")
    if S.shape[0] == 0:
        raise ValueError("symmetries: empty; pass at least the identity")
    c = kp.new_zeros(3) if centre is None else as_tensor(centre, "centre", dtype=kp.dtype)
    check_shape(c, (3,), "centre")
    return kp, Rm, tv, S, c


def symmetric_oracle_log_heatmaps(keypoints, R, t, K, symmetries, size: int, sigma: float = 1.0,
                                  centre=None) -> torch.Tensor:
    """Log-heatmaps of a perfect network that cannot tell the symmetric poses apart.

    An object symmetry ``S`` makes the pose ``R S`` look exactly like ``R``, so a network honest
    to the image has, for keypoint ``i``, the equal mixture over the symmetries of Gaussians at
    the keypoint moved by each of them (the paper's Fig. 1: two peaks for the clamp, ellipses
    for a surface of revolution):

    ``p(k_i | I) = (1/|S|) sum_S N(k_i; proj(R (S (K_i - c) + c) + t), sigma^2)``,

    with ``c`` a point on the symmetry axes (``centre``). With the identity alone it equals
    :func:`oracle_log_heatmaps` at the true projections. Every channel is normalised (a mixture
    of normalised heatmaps).

    Args:
        keypoints: object-frame keypoints ``K_i``, metres, shape ``(N, 3)``.
        R: the true rotation ``cam_R_obj``, shape ``(3, 3)``.
        t: the true translation, metres, shape ``(3,)``.
        K: the crop's intrinsics, shape ``(3, 3)``.
        symmetries: the rotations ``S`` to mix over, identity included, shape ``(S, 3, 3)``
            (e.g. ``ObjectModel.symmetries()``; a continuous symmetry as its sampled turns).
        size: the crop side ``r`` in pixels.
        sigma: the Gaussians' width in pixels, positive.
        centre: a point ``c`` on the symmetry axes, object frame, metres, shape ``(3,)``
            (default: the origin, where kipode's procedural objects have their axes).

    Returns:
        ``(N, r, r)`` log-heatmaps (``[i, v, u]``) in the dtype of ``keypoints`` (float32 for
        integer input).

    Example:
        >>> K = torch.tensor([[100.0, 0, 16], [0, 100.0, 16], [0, 0, 1]], dtype=torch.float64)
        >>> half_turn = torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=torch.float64))
        >>> S = torch.stack([torch.eye(3, dtype=torch.float64), half_turn])
        >>> kp = torch.tensor([[0.05, 0.0, 0.0]], dtype=torch.float64)
        >>> h = symmetric_oracle_log_heatmaps(kp, torch.eye(3), torch.tensor([0.0, 0, 1]), K, S, size=32)
        >>> [round(float(h[0, 16, u].exp()), 3) for u in (11, 16, 21)]  # two peaks, 5 px either side
        [0.08, 0.0, 0.08]
    """
    kp, Rm, tv, S, c = _symmetric_pose(keypoints, R, t, symmetries, centre)
    moved = (kp - c) @ S.transpose(-1, -2) + c  # (S, N, 3): S (K_i - c) + c
    uv = project(transform_points(Rm, tv, moved), K)  # (S, N, 2) crop pixels
    log_h = oracle_log_heatmaps(uv, size, sigma)  # (S, N, r, r), each channel normalised
    return torch.logsumexp(log_h, dim=0) - math.log(S.shape[0])  # (N, r, r): the equal mixture


def symmetry_mixtures(objects, n_continuous: int = ORACLE_TURNS) -> dict[int, torch.Tensor]:
    """obj_id -> the symmetries ``(S, 3, 3)`` (identity first) of each symmetric object in ``objects``.

    What ``python -m kipode evaluate --oracle-symmetric`` mixes the oracle's Gaussians over; a
    continuous symmetry is sampled as ``n_continuous`` turns. Objects without a symmetry besides
    the identity are left out (they get one Gaussian per keypoint).

    Args:
        objects: ``ObjectModel`` objects (procedural, or a dataset's own).
        n_continuous: turns about a continuous symmetry axis.

    Example:
        >>> from kipode.objects import default_objects
        >>> {i: tuple(S.shape) for i, S in symmetry_mixtures(default_objects(), 8).items()}
        {2: (2, 3, 3), 4: (8, 3, 3)}
    """
    out = {o.obj_id: o.symmetries(n_continuous) for o in objects}
    return {i: S for i, S in out.items() if S.shape[0] > 1}


def _cells_near(recursion: int, centres: torch.Tensor, reach: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The pairs ``(cell, centre)``: cells of the grid at ``recursion`` within ``reach`` radians of a centre.

    Level by level from recursion 0: a cell is searched further while it lies within
    ``reach + 2 * spacing`` of a centre, since each of its descendants lies within two of its
    level's spacings of it (a child within one spacing of its parent, :func:`kipode.so3.grid_spacing`,
    and the spacings halve). Returns two ``(P,)`` int64 tensors: cell indices and centre indices.
    """

    cand = torch.arange(grid_size(0))
    for s in range(recursion + 1):
        G = grid_rotations(s, cand, dtype=torch.float64)
        margin = 0.0 if s == recursion else 2.0 * grid_spacing(s)
        hits = []
        for start in range(0, len(cand), 4096):  # (4096, C) angles at a time
            d = geodesic_distance(G[start:start + 4096, None], centres[None])
            hits.append((d <= reach + margin).nonzero() + torch.tensor([start, 0]))
        hit = torch.cat(hits) if hits else torch.zeros(0, 2, dtype=torch.int64)
        if s == recursion:
            return cand[hit[:, 0]], hit[:, 1]
        cand = children(torch.unique(cand[hit[:, 0]])).reshape(-1)
    raise AssertionError("unreachable")  # the loop returns at s == recursion


def symmetric_oracle_distribution(keypoints, R, t, K, symmetries, size: int, recursion: int, *,
                                  sigma: float = 1.0, centre=None, t_est=None, translation_steps: int = 11,
                                  translation_extent: float = 0.010, reach_deg: float = 12.0):
    """The exact rotation distribution behind :func:`symmetric_oracle_log_heatmaps`, on the HEALPix grid.

    The symmetric oracle's heatmaps are the marginals of a known joint: with probability
    ``1/|S|`` the image shows the pose ``R S``, and then each keypoint lies at its projection
    moved by ``S`` with its own independent Gaussian error. By Eq. 3 a pose is as likely as this
    joint at its projected keypoints, so the exact answer is the mixture over the symmetries of
    the products of the Gaussians (Eq. 4 holds *within* each component, not across them):

    ``p(R, t | I) ∝ (1/|S|) sum_S prod_i N_S,i(k_theta,i)``,

    with ``N_S,i`` component ``S``'s Gaussian heatmap of keypoint ``i`` (:func:`oracle_log_heatmaps`),
    read as the engine reads any heatmap (bilinear in the logs, the same out-of-crop floor),
    marginalised over the same translation grid and normalised as
    :func:`kipode.distribution.rotation_distribution` normalises: it is what the engine would give
    for these heatmaps if it knew their joint, so approximations can be scored against it on the
    same grid (``kipode.distribution.kl_divergence(exact, approximation)``). Like every density read
    at the grid's cell centres, it is as coarse as the grid: a peak narrower than a cell is sampled
    at one point of its flank.

    The scheme. Component ``S``'s product falls off fast away from the rotation ``R S`` (a few
    degrees for 1 px Gaussians on a 64 px crop), so it is evaluated only at the cells within
    ``reach_deg`` of ``R S`` (found level by level down the hierarchy; at least three grid spacings),
    with the engine's Eq. 4 (:func:`kipode.likelihood.grid_log_likelihood`, ``"independent"``) on
    its own heatmaps; the components are summed per cell in log space. Cells beyond every
    component's reach get zero mass. A warning says when the reach looks too short, the components
    holding more than 1e-4 of the mass in the outer grid spacing of their reach: raise ``reach_deg``.

    Args:
        keypoints, R, t, K, symmetries, size, sigma, centre: as for :func:`symmetric_oracle_log_heatmaps`
            (``(N, 3)`` metres, ``(3, 3)``, ``(3,)`` metres, ``(3, 3)``, ``(S, 3, 3)``, pixels,
            pixels, ``(3,)`` metres).
        recursion: the HEALPix recursion of the grid (``72 * 8**s`` cells).
        t_est: ``(3,)`` the translation grid's centre, metres (default ``t``: the true position,
            as the paper's pictures use).
        translation_steps, translation_extent: the translation grid, as for
            :func:`kipode.distribution.rotation_distribution` (11 x 11 over 10 mm).
        reach_deg: how far from each ``R S`` its component is evaluated, degrees, in ``(0, 180]``.

    Returns:
        A :class:`kipode.distribution.RotationDistribution` on ``healpix_grid(recursion)`` in the
        dtype of ``keypoints`` (float32 for integer input).

    Example:
        >>> K = torch.tensor([[100.0, 0, 15.5], [0, 100.0, 15.5], [0, 0, 1]], dtype=torch.float64)
        >>> half_turn = torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=torch.float64))
        >>> S = torch.stack([torch.eye(3, dtype=torch.float64), half_turn])
        >>> kp = torch.tensor([[0.03, 0.0, 0.0], [0.0, 0.02, 0.01], [0.01, 0.0, 0.03]], dtype=torch.float64)
        >>> d = symmetric_oracle_distribution(kp, torch.eye(3), torch.tensor([0.0, 0, 0.5]), K, S, 32, 2,
        ...                                   reach_deg=180)  # 3 keypoints: wide components, every cell
        >>> [round(float(d.mass[geodesic_distance(d.grid, X) < 0.6].sum()), 2) for X in S]  # near R, R S
        [0.48, 0.48]
    """
    import warnings


    kp, Rm, tv, S, c = _symmetric_pose(keypoints, R, t, symmetries, centre)
    t0 = tv if t_est is None else as_tensor(t_est, "t_est", dtype=kp.dtype)
    check_shape(t0, (3,), "t_est")
    s = check_recursion(recursion)
    number = isinstance(reach_deg, (int, float, np.integer, np.floating)) and not isinstance(reach_deg, bool)
    if not (number and math.isfinite(reach_deg) and 0 < reach_deg <= 180):
        raise ValueError(f"reach_deg: must be a number of degrees in (0, 180], got {reach_deg!r}")
    # at least three spacings: the nearest cells of each R S are in (one spacing), and the edge checked
    # below, the outer spacing, lies well away from the component's centre on a coarse grid
    reach = max(math.radians(reach_deg), 3.0 * grid_spacing(s))

    moved = (kp - c) @ S.transpose(-1, -2) + c  # (S, N, 3): S (K_i - c) + c
    log_h = oracle_log_heatmaps(project(transform_points(Rm, tv, moved), K), size, sigma)  # (S, N, r, r)
    modes = Rm.to(torch.float64) @ S.to(torch.float64)  # (S, 3, 3): the rotation of each component
    cells, comp = _cells_near(s, modes, reach)  # (P,) pairs within reach
    ll = torch.empty(len(cells), dtype=torch.float64)
    edge = torch.zeros(len(cells), dtype=torch.bool)  # the pairs at the edge of their component's reach
    for j in range(S.shape[0]):
        sel = (comp == j).nonzero().squeeze(-1)
        G = grid_rotations(s, cells[sel], dtype=kp.dtype)  # (P_j, 3, 3)
        ll[sel] = grid_log_likelihood(log_h[j], kp, G, t0, K, translation_steps, translation_extent,
                                      "independent").to(torch.float64)  # (P_j,): Eq. 4 within component j
        edge[sel] = geodesic_distance(G.to(torch.float64), modes[j]) > reach - grid_spacing(s)
    # log sum over the components of each cell
    uniq, inv = torch.unique(cells, return_inverse=True)
    top = torch.full((len(uniq),), -math.inf, dtype=torch.float64).scatter_reduce(0, inv, ll, "amax")
    mix = top + torch.zeros(len(uniq), dtype=torch.float64).index_add_(0, inv, (ll - top[inv]).exp()).log()
    # Too short a reach: the components still hold mass at the edge of their reach (the outer spacing),
    # so they would hold some beyond it too.
    at_edge = float(torch.logsumexp(ll[edge], 0) - torch.logsumexp(mix, 0)) if bool(edge.any()) else -math.inf
    if at_edge > math.log(1e-4):
        warnings.warn(f"reach_deg: {reach_deg:g} degrees looks too short: the components hold "
                      f"{math.exp(at_edge):.1e} of the mass in the outer grid spacing of their reach; raise "
                      "reach_deg", stacklevel=2)
    log_density = torch.full((grid_size(s),), -math.inf, dtype=torch.float64)
    log_density[uniq] = mix - math.log(S.shape[0])  # the mixture's 1/|S|
    return RotationDistribution.from_log_density(s, log_density.to(kp.dtype))


# ----------------------------------------------------------------------------- the pose-uncertain oracle

#: The widest law :class:`TangentGaussian` takes, degrees (its density is exact to well below 1e-6
#: of its peak up to here; see :meth:`TangentGaussian.log_density`).
MAX_POSE_NOISE_DEG = 60.0
_SUBPIXELS = 4  # histogram bins per pixel and axis in pose_uncertain_log_heatmaps
_EXACT_MAX_RECURSION = 4  # TangentGaussian.distribution averages the density down to this level at most


def _check_deg(deg) -> float:
    if isinstance(deg, bool) or not isinstance(deg, (int, float, np.integer, np.floating)) or not (
            math.isfinite(deg) and 0 < deg <= MAX_POSE_NOISE_DEG):
        raise ValueError(f"deg: the law's width must be a number of degrees in (0, {MAX_POSE_NOISE_DEG:g}], "
                         f"got {deg!r}")
    return float(deg)


@dataclasses.dataclass(frozen=True, eq=False)
class TangentGaussian:
    """A rotation law known exactly: ``R = centre @ exp([w])``, ``w ~ N(0, sigma^2 I_3)``.

    ``w`` is a rotation vector (radians) in the object frame, ``sigma = radians(deg)`` per axis
    (the rotation angle then averages about ``1.6 sigma``). Make one around a true rotation with
    :func:`pose_uncertainty`.

    Attributes:
        centre: ``(3, 3)`` the law's centre ``cam_R_obj`` (float64).
        deg: the width ``sigma`` in degrees, in ``(0, MAX_POSE_NOISE_DEG]``.

    Example:
        >>> law = TangentGaussian(healpix_grid(2, dtype=torch.float64)[100], 10.0)  # centred on cell 100
        >>> d = law.distribution(2)
        >>> round(float(d.mass.sum()), 6), int(d.log_density.argmax())
        (1.0, 100)
    """

    centre: torch.Tensor
    deg: float

    def __post_init__(self):
        C = as_tensor(self.centre, "centre", dtype=torch.float64)
        check_shape(C, (3, 3), "centre")
        check_finite(C, "centre")
        object.__setattr__(self, "centre", C)
        object.__setattr__(self, "deg", _check_deg(self.deg))

    @property
    def sigma(self) -> float:
        """The width in radians."""
        return math.radians(self.deg)

    def sample(self, n: int, *, generator: torch.Generator | None = None) -> torch.Tensor:
        """``n`` draws ``(n, 3, 3)`` of the law (float64)."""
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
            raise ValueError(f"n: must be a non-negative int, got {n!r}")
        w = self.sigma * torch.randn(int(n), 3, generator=generator, dtype=torch.float64)
        return self.centre @ rotvec_to_rotmat(w)

    def log_density(self, R) -> torch.Tensor:
        """The law's log density ``(*,)`` at rotations ``R (*, 3, 3)`` (the SO(3) measure of volume pi^2).

        The push-forward of the Gaussian through ``exp``: with ``theta`` the angle of
        ``centre^T R``, the rotation vectors mapping to ``R`` have lengths ``theta`` and
        ``2 pi - theta`` (and longer ones, below ``exp(-(2 pi)^2 / (2 sigma^2))``: left out), and the
        Haar measure is ``2 (1 - cos theta) / theta^2 d^3w / 8`` in these coordinates, so
        ``p(R) = sum_k N_3(theta_k; sigma) 2 theta_k^2 / sin^2(theta / 2)``. The image of length
        ``2 pi - theta`` is counted only past ``theta = pi / 2``, where it can matter (elsewhere it
        is below ``exp(-(3 pi / 2)^2 / (2 sigma^2))``, 1e-6 at 60 degrees).
        """
        R = as_tensor(R, "R", dtype=torch.float64)
        check_shape(R, ("*", 3, 3), "R")
        Rf, batch = flatten_batch_dims(R, end_dim=-3)
        theta = geodesic_distance(self.centre, Rf)  # (B,) the angle of centre^T R, in [0, pi]
        s2 = self.sigma**2
        log_norm = -1.5 * math.log(2 * math.pi * s2)  # of the 3-D Gaussian
        half = theta / 2
        # theta / (2 sin(theta / 2)) -> 1 at theta = 0: the small-angle branch avoids 0 / 0
        ratio = torch.where(half < 1e-6, torch.ones_like(half), half / torch.sin(half.clamp(min=1e-6)))
        near = log_norm - theta**2 / (2 * s2) + math.log(8.0) + 2 * torch.log(ratio)
        far_len = 2 * math.pi - theta
        far = (log_norm - far_len**2 / (2 * s2) + math.log(2.0) + 2 * torch.log(far_len)
               - 2 * torch.log(torch.sin(half).clamp(min=1e-300)))
        far = torch.where(theta > math.pi / 2, far, torch.full_like(far, -math.inf))
        return unflatten_batch_dims(torch.logaddexp(near, far), batch)

    def distribution(self, recursion: int):
        """The exact rotation distribution on the HEALPix grid of ``recursion`` (float64).

        Each cell gets the law's mass in it: its density averaged over the cell's descendants two
        levels deeper (64 points, cells ``64 i .. 64 i + 63`` of the deeper grid; never deeper
        than recursion 4, whose cached grid is 21 MB), normalised as a
        :class:`kipode.distribution.RotationDistribution`. The density at the cells' centres
        alone would be too sharp where the law is no wider than a cell (its 0.9 regions held
        the truth 85 % of the time at 10 degrees on recursion 2; the averages hold it 90 %).
        """

        s = check_recursion(recursion)
        deep = max(s, min(s + 2, _EXACT_MAX_RECURSION))
        k = 8 ** (deep - s)
        fine = healpix_grid(deep, dtype=torch.float64)  # cached; cell i's descendants are k i .. k i + k - 1
        ld = torch.cat([self.log_density(G) for G in fine.split(1 << 18)]).view(grid_size(s), k)
        return RotationDistribution.from_log_density(s, torch.logsumexp(ld, -1) - math.log(k))  # mean density


def pose_uncertainty(R_true, deg: float, *, generator: torch.Generator | None = None) -> TangentGaussian:
    """The law of width ``deg`` whose centre is drawn around ``R_true`` from the same noise.

    ``centre = R_true @ exp([w0])``, ``w0 ~ N(0, sigma^2 I_3)``: ``R_true`` is then a draw from
    the returned law (the noise is symmetric), so the law is a calibrated exact answer.

    Args:
        R_true: ``(3, 3)`` the true rotation ``cam_R_obj``.
        deg: the width in degrees.
        generator: a seeded ``torch.Generator`` for a reproducible centre.

    Example:
        >>> from kipode.so3 import geodesic_distance
        >>> law = pose_uncertainty(torch.eye(3), 10.0, generator=torch.Generator().manual_seed(0))
        >>> 0 < math.degrees(float(geodesic_distance(law.centre, torch.eye(3, dtype=torch.float64)))) < 40
        True
    """
    deg = _check_deg(deg)
    R = as_tensor(R_true, "R_true", dtype=torch.float64)
    check_shape(R, (3, 3), "R_true")
    check_finite(R, "R_true")
    w0 = math.radians(deg) * torch.randn(3, generator=generator, dtype=torch.float64)
    return TangentGaussian(R @ rotvec_to_rotmat(w0), deg)


def pose_uncertain_log_heatmaps(keypoints, law: TangentGaussian, t, K, size: int, *, samples: int = 50_000,
                                blur: float = 0.5, generator: torch.Generator | None = None) -> torch.Tensor:
    """The keypoint marginals of a rotation law at a known position, as log-heatmaps.

    ``samples`` draws of ``R`` from ``law``; keypoint ``i`` of each projects to
    ``proj(R K_i + t)`` (a projection outside the crop is moved onto its border) and adds a
    Gaussian of ``blur`` pixels there, normalised over the crop
    (:func:`kipode.data.crops.gaussian_log_heatmaps`); the heatmap is the mean of the ``samples``
    Gaussians, in logs. The mean is computed through a histogram of the projections on quarter
    pixels (splatted bilinearly, which keeps each projection's mean exact and widens it by
    ``1 / sqrt(96)`` px): ``p_i = W^T H_i W`` with ``W`` the Gaussians of the bin centres.

    Args:
        keypoints: ``(N, 3)`` object-frame keypoints, metres.
        law: the rotation law (:class:`TangentGaussian`).
        t: ``(3,)`` the true translation, metres.
        K: ``(3, 3)`` the crop's intrinsics.
        size: the crop side ``r`` in pixels.
        samples: draws of the law (Monte Carlo: the heatmaps' relative noise falls as
            ``1 / sqrt(samples)``).
        blur: each draw's Gaussian, pixels (the plain oracle's sigma in the limit ``deg -> 0``).
        generator: a seeded ``torch.Generator`` for reproducible heatmaps.

    Returns:
        ``(N, r, r)`` log-heatmaps (``[i, v, u]``), float64, each channel normalised.

    Example:
        >>> K = torch.tensor([[250.0, 0, 31.5], [0, 250.0, 31.5], [0, 0, 1]], dtype=torch.float64)
        >>> kp = torch.tensor([[0.04, 0.0, 0.0], [0.0, 0.03, 0.01]], dtype=torch.float64)
        >>> law = TangentGaussian(torch.eye(3, dtype=torch.float64), 10.0)
        >>> h = pose_uncertain_log_heatmaps(kp, law, torch.tensor([0, 0, 0.5]), K, 64, samples=5000,
        ...                                 generator=torch.Generator().manual_seed(0))
        >>> h.shape, [round(float(c), 6) for c in h.exp().sum((-1, -2))]
        (torch.Size([2, 64, 64]), [1.0, 1.0])
    """
    if not isinstance(law, TangentGaussian):
        raise TypeError(f"law: expected a TangentGaussian, got {type(law).__name__}")
    kp = as_tensor(keypoints, "keypoints", dtype=torch.float64)
    check_shape(kp, (None, 3), "keypoints")
    check_finite(kp, "keypoints")
    tv = as_tensor(t, "t", dtype=torch.float64)
    check_shape(tv, (3,), "t")
    Km = as_tensor(K, "K", dtype=torch.float64)
    check_shape(Km, (3, 3), "K")
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or size < 2:
        raise ValueError(f"size: must be an int >= 2 (pixels), got {size!r}")
    if isinstance(samples, bool) or not isinstance(samples, (int, np.integer)) or samples < 1:
        raise ValueError(f"samples: must be a positive int, got {samples!r}")
    if not (isinstance(blur, (int, float)) and math.isfinite(blur) and blur > 0):
        raise ValueError(f"blur: must be a positive number of pixels, got {blur!r}")
    n, r, q = kp.shape[0], int(size), _SUBPIXELS
    nb = q * r  # histogram bins per axis, bin b centred at (b + 0.5) / q - 0.5 pixels
    X = transform_points(law.sample(int(samples), generator=generator), tv, kp)  # (S, N, 3)
    if bool((X[..., 2] <= 0).any()):
        raise ValueError("t: some draws put keypoints at or behind the camera (Z <= 0)")
    x = ((project(X, Km) + 0.5) * q - 0.5).clamp(0, nb - 1)  # (S, N, 2) in bin units; outside -> border
    base = torch.floor(x).clamp(max=nb - 2)
    a, b = (x - base).unbind(-1)  # (S, N) bilinear fractions along u and v
    bu, bv = base[..., 0].long(), base[..., 1].long()
    chan = torch.arange(n)[None, :] * (nb * nb)  # (1, N)
    hist = torch.zeros(n * nb * nb, dtype=torch.float64)
    for du, dv, w in ((0, 0, (1 - a) * (1 - b)), (1, 0, a * (1 - b)), (0, 1, (1 - a) * b), (1, 1, a * b)):
        hist.index_add_(0, (chan + (bv + dv) * nb + (bu + du)).reshape(-1), w.reshape(-1))
    hist = hist.view(n, nb, nb) / samples  # [i, bin_v, bin_u]
    # W[b, u]: the 1-D Gaussian (over u) at bin centre b: the u-marginal of gaussian_log_heatmaps at
    # (centre_b, 0), whose v-factor sums to one
    centres = (torch.arange(nb, dtype=torch.float64) + 0.5) / q - 0.5
    W = gaussian_log_heatmaps(torch.stack([centres, torch.zeros_like(centres)], -1), r, float(blur))
    W = W.exp().sum(-2)  # (nb, r)
    p = W.T @ hist @ W  # (N, r, r): p[i, v, u] = sum over bins of H[i, bv, bu] W[bv, v] W[bu, u]
    # in logs, never -inf (1e-300 is far below any floor), renormalised against rounding
    return torch.log_softmax(torch.log(p.clamp(min=1e-300)).flatten(1), -1).view(n, r, r)


def pose_uncertain_oracle(cases: Sequence, deg: float, *, samples: int = 50_000, blur: float = 0.5,
                          seed: int = 0, size: int | None = None,
                          margin: int = 0) -> tuple[list, list[TangentGaussian]]:
    """Evaluation cases with the pose-uncertain oracle's heatmaps, and the exact law of each.

    For case ``i``: the law :func:`pose_uncertainty` ``(case.R, deg)`` around its true rotation,
    its keypoint marginals at the true position (:func:`pose_uncertain_log_heatmaps`), and the
    position estimate set to the true position (the oracle knows it). The draws of case ``i``
    come from a generator seeded with ``(seed, i)``. ``law.distribution(recursion)`` is the exact
    answer to score approximations against (``exact=`` of
    :func:`kipode.compare.compare_approximations`).

    Args:
        cases: evaluation cases (``kipode.cases.EvalCase``: their keypoints, K, R, t are used,
            their heatmaps only for the crop side).
        deg: the law's width, degrees.
        samples, blur: as for :func:`pose_uncertain_log_heatmaps`.
        seed: the seed of the centres and the samples.
        size: the crop side (default: each case's heatmap side).
        margin: pixels added on every side of each crop (its intrinsics shifted to match), so that
            a turned object's keypoints stay inside: a heatmap holds its marginal only within the
            crop, and the paper's crops are cut just 20 % larger than the object (``0``: as cut).

    Returns:
        ``(new_cases, laws)``: copies of the cases with the oracle's heatmaps (in each case's
        heatmap dtype), ``t_est = t`` and, with a margin, the widened crop's ``K``; and their laws,
        in the cases' order.
    """
    if isinstance(margin, bool) or not isinstance(margin, int) or margin < 0:
        raise ValueError(f"margin: must be a non-negative int (pixels), got {margin!r}")
    deg = _check_deg(deg)
    out, laws = [], []
    for i, case in enumerate(cases):
        state = np.random.SeedSequence([int(seed), i]).generate_state(2, dtype=np.uint32)
        g = torch.Generator().manual_seed(int(state[0]) << 32 | int(state[1]))
        law = pose_uncertainty(case.R, deg, generator=g)
        h = case.log_heatmaps
        r = (int(h.shape[-1]) if size is None else size) + 2 * margin
        K = as_tensor(case.K, "K").to(torch.float64).clone()
        K[:2] += margin * K[2:3]  # the crop's pixel (0, 0) moves to (margin, margin)
        heat = pose_uncertain_log_heatmaps(case.keypoints, law, case.t, K, r, samples=samples, blur=blur,
                                           generator=g)
        t = as_tensor(case.t, "t")
        out.append(dataclasses.replace(case, log_heatmaps=heat.to(h.dtype if h.is_floating_point() else
                                                                   torch.float32), t_est=t.clone(),
                                       K=K if margin else case.K))
        laws.append(law)
    return out, laws


def centred_cases(keypoints, n_per_object: int, *, size: int = 64, span: float = 0.8, depth: float = 0.6,
                  names=None, seed: int = 0) -> list:
    """Evaluation cases without images: each object at random rotations, centred in its crop.

    The pose-uncertain oracle's heatmaps are the exact marginals of its rotation law only while
    every keypoint stays inside the crop (a heatmap cannot hold mass beyond its border); a crop cut
    tight around the object, as the paper's protocol cuts it, truncates them once the object turns.
    These cases leave room instead: the object sits on the optical axis at ``depth`` with a focal
    length that makes its largest keypoint radius, at that depth, ``span / 2`` of the crop side
    (perspective takes the nearest keypoints a little further out). Their heatmaps are
    the plain oracle's (:func:`oracle_log_heatmaps`, 1 px) at the true projections.

    Args:
        keypoints: obj_id -> ``(N, 3)`` object-frame keypoints, metres.
        n_per_object: cases per object.
        size: the crop side, pixels.
        span: twice the largest keypoint radius at the object's depth, as a fraction of the crop
            side (0.8: about 40 % of the side from the centre).
        depth: the object's distance, metres.
        names: obj_id -> name (default ``obj_<id>``).
        seed: seed of the rotations (uniform on SO(3)).

    Returns:
        A list of ``kipode.cases.EvalCase``, object after object, float64 poses.
    """

    if isinstance(n_per_object, bool) or not isinstance(n_per_object, int) or n_per_object < 1:
        raise ValueError(f"n_per_object: must be a positive int, got {n_per_object!r}")
    if not 0 < span < 1:
        raise ValueError(f"span: must lie in (0, 1), got {span!r}")
    g = torch.Generator().manual_seed(int(seed))
    t = torch.tensor([0.0, 0.0, float(depth)], dtype=torch.float64)
    out = []
    for oid, kp in keypoints.items():
        kp = as_tensor(kp, "keypoints").to(torch.float64)
        f = 0.5 * span * size * depth / float(kp.norm(dim=-1).max())
        c = (size - 1) / 2
        K = torch.tensor([[f, 0.0, c], [0.0, f, c], [0.0, 0.0, 1.0]], dtype=torch.float64)
        for R in random_rotations(n_per_object, generator=g, dtype=torch.float64):
            h = oracle_log_heatmaps(project(transform_points(R, t, kp), K), size).to(torch.float32)
            name = (names or {}).get(int(oid), f"obj_{int(oid)}")
            out.append(EvalCase(name, h, kp, K, t.clone(), R, t.clone()))
    return out
