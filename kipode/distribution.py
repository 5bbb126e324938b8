"""The normalised rotation distribution of section 3.3: sample SE(3), normalise, marginalise.

The scheme (the paper's experiments): the rotation grid is the HEALPix grid at ``recursion``
(:func:`kipode.so3.healpix_grid`, ``M = 72 * 8**s`` cells of volume ``pi**2 / M``); the
translation grid is ``T x T`` points ``t_est + (dx, dy, 0)`` in the image plane (11 x 11 over
10 mm x 10 mm). Every one of the ``M * T**2`` poses gets the unnormalised log-likelihood of
Eq. 6 (or Eq. 4, a tau, or any approximation of :mod:`kipode.approximations`); masses are
normalised in log space over all poses, and the rotation marginal sums a rotation's masses over
the translations:

    ``P(R_i) = sum_t P(R_i, t)``,   ``p(R_i) = P(R_i) / V``,   ``V = pi**2 / M``.

Densities are w.r.t. the SO(3) measure of total volume ``pi**2``: the uniform distribution has
``log p = -log(pi**2) = -2.2895`` everywhere, and on ``M`` cells ``log p <= log(M / pi**2)``
(6.1, 8.2, 10.3, 12.4 for recursions 2 to 5).

:class:`RotationDistribution` holds the result and reads it: the log-likelihood of a rotation
(the density of the cell holding it, the paper's metric), the mode, IPDF's spread (expected
angular error) and the credible mass (for calibration).

Coarse-to-fine (:func:`refined_rotation_distribution`, as SpyroPose does): evaluate a coarse
level densely, keep the ``keep`` cells of most mass, evaluate their 8 children each at the next
level, keep the best ``keep`` of those, and so on down to ``recursion``. The result is a
partition of SO(3) into cells of mixed levels: refined cells carry the density evaluated at
their own level, cells not refined keep their coarse density, and the masses (density times
each cell's own volume) are normalised over the whole partition.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from kipode._checks import as_tensor, check_shape, flatten_batch_dims, is_positive_int, unflatten_batch_dims
from kipode.approximations import Approximation, CropContext, parse_approximation
from kipode.likelihood import COUPLED, check_log_heatmaps, grid_log_likelihood
from kipode.so3 import check_recursion, grid_recursion, grid_rotations, grid_size, healpix_grid, nearest

__all__ = [
    "LOG_UNIFORM",
    "log_density_bound",
    "RotationDistribution",
    "rotation_distribution",
    "refined_rotation_distribution",
    "refine_by_score",
    "kl_divergence",
]

#: The log density of the uniform distribution on SO(3): ``-log(pi**2) = -2.2895``.
LOG_UNIFORM = -2.0 * math.log(math.pi)


def log_density_bound(recursion: int) -> float:
    """The largest log density a grid of ``recursion`` can hold: all mass in one cell, ``log(M / pi**2)``.

    Example:
        >>> [round(log_density_bound(s), 1) for s in range(2, 6)]
        [6.1, 8.2, 10.3, 12.4]
    """
    return math.log(grid_size(recursion)) + LOG_UNIFORM


def _log_volume(levels: torch.Tensor) -> torch.Tensor:
    """``log(pi**2 / (72 * 8**level))``: the log volume of cells at ``levels`` (float64)."""
    return -LOG_UNIFORM - math.log(72.0) - levels.to(torch.float64) * math.log(8.0)


@dataclass(frozen=True, eq=False)
class RotationDistribution:
    """A normalised distribution over the cells of an SO(3) grid.

    Build one with :func:`rotation_distribution`, :func:`refined_rotation_distribution`,
    :meth:`uniform` or :meth:`from_log_density`; the fields are read-only by convention.

    Attributes:
        grid: ``(M, 3, 3)`` the cells' rotations.
        log_density: ``(M,)`` natural log of the density w.r.t. the SO(3) measure of volume
            ``pi**2`` (uniform: ``-2.2895``); ``-inf`` for cells of zero mass.
        mass: ``(M,)`` probability masses, summing to 1.
        recursion: the HEALPix recursion when ``grid`` is a whole HEALPix level, else ``None``
            (a refined, mixed-level partition, or an arbitrary equal-volume set of rotations).
        levels: ``(M,)`` the HEALPix recursion of each cell of a refined partition, else ``None``.
        cells: ``(M,)`` each cell's index within its level for a refined partition, else ``None``.

    Example:
        >>> u = RotationDistribution.uniform(2)
        >>> len(u), round(float(u.log_density[0]), 4), round(float(u.mass.sum()), 6)
        (4608, -2.2895, 1.0)
        >>> round(float(u.log_likelihood(torch.eye(3))), 4)
        -2.2895
    """

    grid: torch.Tensor
    log_density: torch.Tensor
    mass: torch.Tensor
    recursion: int | None = None
    levels: torch.Tensor | None = None
    cells: torch.Tensor | None = None
    _sorted: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self):
        M = self.grid.shape[0]
        check_shape(self.grid, (M, 3, 3), "grid")
        check_shape(self.log_density, (M,), "log_density")
        check_shape(self.mass, (M,), "mass")
        if self.recursion is not None and grid_size(self.recursion) != M:
            raise ValueError(f"recursion: a grid of recursion {self.recursion} has "
                             f"{grid_size(self.recursion)} cells, got {M}")
        if (self.levels is None) != (self.cells is None):
            raise ValueError("levels, cells: give both (a refined partition) or neither")

    def __len__(self) -> int:
        return self.grid.shape[0]

    def __repr__(self) -> str:
        kind = f"recursion={self.recursion}" if self.recursion is not None else (
            f"refined levels {int(self.levels.min())}..{int(self.levels.max())}" if self.levels is not None
            else "arbitrary grid")
        top = float(self.log_density.max())
        return f"RotationDistribution({len(self)} cells, {kind}, max log density {top:.3f})"

    # ------------------------------------------------------------------ constructors

    @classmethod
    def uniform(cls, recursion: int, *, dtype: torch.dtype | None = None) -> RotationDistribution:
        """The uniform distribution on the HEALPix grid of ``recursion``: ``log p = -log(pi**2)``.

        Example:
            >>> RotationDistribution.uniform(0).mass[:3]
            tensor([0.0139, 0.0139, 0.0139])
        """
        s = check_recursion(recursion)
        grid = healpix_grid(s, dtype=dtype)
        M = grid.shape[0]
        return cls(grid, torch.full((M,), LOG_UNIFORM, dtype=grid.dtype),
                   torch.full((M,), 1.0 / M, dtype=grid.dtype), s)

    @classmethod
    def from_log_density(cls, grid, log_density) -> RotationDistribution:
        """A distribution from (unnormalised) log densities on equal-volume cells.

        Args:
            grid: an int recursion (the HEALPix grid), or rotations ``(M, 3, 3)``. A tensor equal
                to a HEALPix level is recognised as that level; any other set of rotations is
                taken as ``M`` cells of equal volume ``pi**2 / M``, read by exhaustive search.
            log_density: ``(M,)`` log densities up to an additive constant; ``-inf`` is a cell of
                zero mass (e.g. a point mass: ``-inf`` everywhere but one cell).

        Returns:
            The normalised distribution: ``mass = softmax(log_density)``,
            ``log_density = log(mass) + log(M / pi**2)``.

        Example:
            >>> ld = torch.full((72,), -math.inf)
            >>> ld[5] = 0.0
            >>> d = RotationDistribution.from_log_density(0, ld)
            >>> float(d.mass[5]), round(float(d.log_density[5]), 4), round(log_density_bound(0), 4)
            (1.0, 1.9872, 1.9872)
        """
        if isinstance(grid, (int, np.integer)) and not isinstance(grid, bool):
            s = check_recursion(grid, "grid")
            ld = _check_log_density(log_density, grid_size(s))
            G = healpix_grid(s, dtype=ld.dtype if ld.is_floating_point() else None, device=ld.device)
        else:
            G = as_tensor(grid, "grid")
            if not G.is_floating_point():
                G = G.to(torch.get_default_dtype())
            check_shape(G, (None, 3, 3), "grid")
            if G.shape[0] == 0:
                raise ValueError("grid: empty")
            ld = _check_log_density(log_density, G.shape[0])

            s = grid_recursion(G)
        ld = ld.to(dtype=G.dtype, device=G.device)
        log_mass = torch.log_softmax(ld.to(torch.float64), 0)
        log_d = log_mass + (math.log(G.shape[0]) + LOG_UNIFORM)
        return cls(G, log_d.to(G.dtype), log_mass.exp().to(G.dtype), s)

    @classmethod
    def _from_cells(cls, levels: torch.Tensor, cells: torch.Tensor, log_density: torch.Tensor,
                    dtype: torch.dtype) -> RotationDistribution:
        """A mixed-level partition from unnormalised log densities (normalised with each cell's volume)."""
        log_mass = torch.log_softmax(log_density.to(torch.float64) + _log_volume(levels), 0)
        log_d = log_mass - _log_volume(levels)
        grid = torch.empty(len(cells), 3, 3, dtype=dtype, device=cells.device)
        for s in torch.unique(levels).tolist():
            sel = levels == s
            grid[sel] = grid_rotations(int(s), cells[sel], dtype=dtype)
        return cls(grid, log_d.to(dtype), log_mass.exp().to(dtype), None, levels, cells)

    # ------------------------------------------------------------------ reading

    def nearest(self, R) -> torch.Tensor:
        """Index ``(*,)`` of the cell holding each rotation ``R (*, 3, 3)``.

        A whole HEALPix level: the nearest grid rotation (:func:`kipode.so3.nearest`). A refined
        partition: the nearest rotation at the finest level, then the cell of the partition that
        is it or its ancestor (the hierarchy's cells are nested). Any other grid: the nearest
        rotation by exhaustive search.
        """
        R = as_tensor(R, "R")
        if not R.is_floating_point():
            R = R.to(self.grid.dtype)
        check_shape(R, ("*", 3, 3), "R")
        if self.recursion is not None:
            return nearest(self.recursion, R)
        if self.levels is None:
            return nearest(self.grid, R)
        Rf, batch = flatten_batch_dims(R, end_dim=-3)
        keys, order, lo, hi = self._cell_keys()
        fine = nearest(hi, Rf).to(keys.device)  # (B,)
        out = torch.full_like(fine, -1)
        for s in range(hi, lo - 1, -1):  # the deepest level that holds the rotation's ancestor
            k = _level_offset(s) + torch.div(fine, 8 ** (hi - s), rounding_mode="floor")
            pos = torch.searchsorted(keys, k).clamp(max=len(keys) - 1)
            hit = (keys[pos] == k) & (out < 0)
            out = torch.where(hit, order[pos], out)
        if bool((out < 0).any()):  # cannot happen for a partition built by this module
            raise RuntimeError("RotationDistribution: the refined cells do not cover SO(3)")
        return unflatten_batch_dims(out, batch)

    def _cell_keys(self):
        if "keys" not in self._sorted:
            lev = self.levels.to(torch.int64)
            key = torch.tensor([_level_offset(s) for s in range(int(lev.max()) + 1)],
                               dtype=torch.int64, device=lev.device)[lev] + self.cells.to(torch.int64)
            keys, order = torch.sort(key)
            self._sorted["keys"] = (keys, order, int(lev.min()), int(lev.max()))
        return self._sorted["keys"]

    def log_likelihood(self, R) -> torch.Tensor:
        """The log density ``(*,)`` at rotations ``R (*, 3, 3)``: its cell's (the paper's metric).

        Example:
            >>> u = RotationDistribution.uniform(1)
            >>> u.log_likelihood(torch.eye(3).expand(2, 3, 3)).shape
            torch.Size([2])
        """
        return self.log_density[self.nearest(R)]

    def mode(self) -> torch.Tensor:
        """The rotation ``(3, 3)`` of the cell of highest density."""
        return self.grid[torch.argmax(self.log_density)]

    def spread(self, R) -> torch.Tensor:
        """IPDF's spread: the expected angular error ``sum_j mass_j * angle(R, grid_j)``, radians ``(*,)``.

        For the uniform distribution this is ``pi/2 + 2/pi = 2.2074`` rad (the mean rotation angle
        of a Haar-random rotation); for a point mass it is the distance to that cell.

        Example:
            >>> round(float(RotationDistribution.uniform(2).spread(torch.eye(3))), 2)
            2.21
        """
        R = as_tensor(R, "R", dtype=self.grid.dtype)
        check_shape(R, ("*", 3, 3), "R")
        Rf, batch = flatten_batch_dims(R, end_dim=-3)
        G = self.grid.reshape(-1, 9).to(torch.float64)
        w = self.mass.to(torch.float64)
        out = torch.zeros(Rf.shape[0], dtype=torch.float64, device=R.device)
        step = max(1, (1 << 22) // max(1, Rf.shape[0]))
        Rq = Rf.reshape(-1, 9).to(torch.float64)
        for m0 in range(0, G.shape[0], step):
            cos = ((Rq @ G[m0:m0 + step].T) - 1.0) / 2.0  # trace(R^T G) = 1 + 2 cos(angle)
            out += torch.acos(cos.clamp(-1.0, 1.0)) @ w[m0:m0 + step]  # clamp: rounding may leave [-1, 1]
        return unflatten_batch_dims(out.to(self.grid.dtype), batch)

    def credible_mass(self, R) -> torch.Tensor:
        """The mass ``(*,)`` of all cells at least as probable (in density) as the cell holding ``R``.

        The smallest highest-density region containing ``R`` has this mass: for a calibrated
        distribution, ``credible_mass(R_true) <= alpha`` holds for a fraction ``alpha`` of the
        images. Ties count as "at least as probable" (the uniform distribution gives 1 everywhere;
        :mod:`kipode.calibration` breaks ties at random).

        Example:
            >>> ld = torch.zeros(72)
            >>> ld[0] = 3.0
            >>> d = RotationDistribution.from_log_density(0, ld)
            >>> G = d.grid
            >>> round(float(d.credible_mass(G[0])), 4), round(float(d.credible_mass(G[1])), 4)
            (0.2205, 1.0)
        """
        idx = self.nearest(R)
        if "mass" not in self._sorted:
            ld_sorted, order = torch.sort(self.log_density)
            tail = self.mass.to(torch.float64)[order].flip(0).cumsum(0).flip(0)  # mass of cells >= each
            self._sorted["mass"] = (ld_sorted, tail.clamp(0.0, 1.0))
        ld_sorted, tail = self._sorted["mass"]
        pos = torch.searchsorted(ld_sorted, self.log_density[idx].reshape(-1).contiguous(), side="left")
        return tail[pos].reshape(idx.shape).to(self.mass.dtype)

    def sample(self, n: int, *, generator: torch.Generator | None = None) -> torch.Tensor:
        """``n`` rotations ``(n, 3, 3)``: cells drawn by mass, each returned as its grid rotation."""
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
            raise ValueError(f"n: must be a non-negative int, got {n!r}")
        idx = torch.multinomial(self.mass.to(torch.float64), int(n), replacement=True, generator=generator)
        return self.grid[idx]


def _level_offset(s: int) -> int:
    """A unique key per (level, cell): cells of level ``s`` start at ``sum_{s' < s} 72 * 8**s'``."""
    return sum(72 * 8**k for k in range(s))


def _check_log_density(log_density, M: int) -> torch.Tensor:
    ld = as_tensor(log_density, "log_density")
    if not ld.is_floating_point():
        ld = ld.to(torch.get_default_dtype())
    check_shape(ld, (M,), "log_density")
    if bool(torch.isnan(ld).any()) or bool((ld == math.inf).any()):
        raise ValueError("log_density: must not contain NaN or +inf")
    if bool(torch.isinf(ld).all()):
        raise ValueError("log_density: is -inf everywhere (no cell has mass)")
    return ld


def rotation_distribution(log_heatmaps, keypoints, K, t_est, recursion: int = 3, translation_steps: int = 11,
                          translation_extent: float = 0.010, approx: Approximation = COUPLED, *,
                          interpolation="bilinear", context: CropContext | None = None,
                          chunk_size: int | None = None, compile: bool | None = None) -> RotationDistribution:
    """The rotation distribution of one crop on the HEALPix grid (section 3.3, Eq. 6).

    Args:
        log_heatmaps: ``(N, r, r)`` log-softmax heatmaps of the crop, ``[i, v, u]``.
        keypoints: ``(N, 3)`` object-frame keypoints, metres.
        K: ``(3, 3)`` intrinsics of the crop.
        t_est: ``(3,)`` estimated object position ``cam_t_obj``, metres: the translation grid's centre.
        recursion: HEALPix recursion of the rotation grid (``72 * 8**s`` rotations).
        translation_steps: translation grid points per image axis (11 in the paper).
        translation_extent: side of the translation grid in metres (0.010 in the paper).
        approx: an :class:`kipode.approximations.Approximation` (default Eq. 6, ``Coupled()``), or a
            spelling :func:`kipode.approximations.parse_approximation` reads (``"independent"``, 8, ...).
        interpolation: heatmap look-up, ``"bilinear"`` or ``"nearest"``.
        context: the crop's :class:`kipode.approximations.CropContext` for a per-crop rule (default:
            the heatmaps, keypoints and ``K`` given).
        chunk_size, compile: passed to :func:`kipode.likelihood.grid_log_likelihood`.

    Returns:
        A :class:`RotationDistribution` on ``healpix_grid(recursion)`` in the heatmaps' dtype.

    Example:
        >>> h = torch.full((3, 8, 8), -math.log(64.0))  # uniform heatmaps carry no information
        >>> kp = torch.tensor([[0.01, 0.0, 0.0], [0.0, 0.01, 0.0], [0.0, 0.0, 0.01]])
        >>> K = torch.tensor([[80.0, 0.0, 3.5], [0.0, 80.0, 3.5], [0.0, 0.0, 1.0]])
        >>> d = rotation_distribution(h, kp, K, torch.tensor([0.0, 0.0, 0.5]), recursion=1)
        >>> d.recursion, round(float(d.log_density.min()), 4), round(float(d.log_density.max()), 4)
        (1, -2.2895, -2.2895)
    """
    s = check_recursion(recursion)
    h = check_log_heatmaps(log_heatmaps)
    grid = healpix_grid(s, dtype=h.dtype, device=h.device)
    ll = grid_log_likelihood(h, keypoints, grid, t_est, K, translation_steps, translation_extent, approx,
                             interpolation, context=context, chunk_size=chunk_size, compile=compile)
    log_mass = torch.log_softmax(ll.to(torch.float64), 0)  # normalise over all M * T^2 poses at once
    log_d = log_mass + (math.log(grid.shape[0]) + LOG_UNIFORM)
    return RotationDistribution(grid, log_d.to(h.dtype), log_mass.exp().to(h.dtype), s)


def refined_rotation_distribution(log_heatmaps, keypoints, K, t_est, recursion: int = 5,
                                  coarse_recursion: int = 3, keep: int | None = None,
                                  translation_steps: int = 11, translation_extent: float = 0.010,
                                  approx: Approximation = COUPLED, *, interpolation="bilinear",
                                  context: CropContext | None = None, chunk_size: int | None = None,
                                  compile: bool | None = None) -> RotationDistribution:
    """Coarse-to-fine: the rotation distribution down to ``recursion``, refined where the mass is.

    ``coarse_recursion`` is evaluated densely; at each level the ``keep`` cells of most mass among
    those just evaluated are split into their 8 children at the next level, down to ``recursion``.
    The returned partition mixes levels: cells refined to ``recursion`` carry their own density,
    cells never refined keep the density of their coarser level (their ``levels`` entry says
    which); masses (density times the cell's own volume) are normalised over the partition.
    ``log_likelihood(R)`` reads the nearest rotation at ``recursion`` and the partition cell that
    holds it (that cell itself, or its coarse ancestor).

    Args:
        log_heatmaps, keypoints, K, t_est, translation_steps, translation_extent, approx,
            interpolation, context, chunk_size, compile: as for :func:`rotation_distribution`.
        recursion: the finest level.
        coarse_recursion: the densely evaluated level, ``<= recursion``.
        keep: cells refined per level (default ``72 * 8**coarse_recursion // 8``, so that every
            level evaluates as many rotations as the coarse one).

    Returns:
        A :class:`RotationDistribution` with ``recursion=None`` and ``levels``, ``cells`` set.

    Example:
        >>> h = torch.full((3, 8, 8), -math.log(64.0))
        >>> kp = torch.tensor([[0.01, 0.0, 0.0], [0.0, 0.01, 0.0], [0.0, 0.0, 0.01]])
        >>> K = torch.tensor([[80.0, 0.0, 3.5], [0.0, 80.0, 3.5], [0.0, 0.0, 1.0]])
        >>> d = refined_rotation_distribution(h, kp, K, torch.tensor([0.0, 0.0, 0.5]), recursion=2,
        ...                                   coarse_recursion=0, keep=10)
        >>> len(d), round(float(d.mass.sum()), 6), round(float(d.log_likelihood(torch.eye(3))), 4)
        (212, 1.0, -2.2895)
    """
    hi = check_recursion(recursion)
    lo = check_recursion(coarse_recursion, "coarse_recursion")
    if lo > hi:
        raise ValueError(f"coarse_recursion: must be <= recursion ({hi}), got {lo}")
    keep = grid_size(lo) // 8 if keep is None else keep
    if not is_positive_int(keep):
        raise ValueError(f"keep: must be a positive int (cells refined per level), got {keep!r}")
    h = check_log_heatmaps(log_heatmaps)
    approx = parse_approximation(approx)
    if context is None:
        context = CropContext(h, torch.as_tensor(keypoints), torch.as_tensor(K))
    kw = dict(translation_steps=translation_steps, translation_extent=translation_extent, approx=approx,
              interpolation=interpolation, context=context, chunk_size=chunk_size, compile=compile)

    return refine_by_score(lambda R: grid_log_likelihood(h, keypoints, R, t_est, K, **kw), recursion=hi,
                           coarse_recursion=lo, keep=keep, dtype=h.dtype, device=h.device)


def refine_by_score(score, *, recursion: int, coarse_recursion: int, keep: int, dtype: torch.dtype,
                    device: torch.device | str = "cpu") -> RotationDistribution:
    """Coarse-to-fine for any unnormalised log density over rotations (one view's, several views').

    ``coarse_recursion`` is scored densely; at each level the ``keep`` cells of most mass among those
    just scored are split into their 8 children at the next level, down to ``recursion``; the other
    cells stay leaves of their level. Masses (density times each cell's own volume) are normalised
    over the partition (:func:`refined_rotation_distribution` explains the result).

    Args:
        score: ``score(R)`` -> ``(m,)`` log densities up to a constant for rotations ``R`` ``(m, 3, 3)``.
        recursion, coarse_recursion: the finest and the densely scored levels (``coarse <= recursion``).
        keep: cells refined per level.
        dtype, device: of the rotations given to ``score`` and of the result.

    Returns:
        A :class:`RotationDistribution` with ``recursion=None`` and ``levels``, ``cells`` set.
    """
    hi, lo = check_recursion(recursion), check_recursion(coarse_recursion, "coarse_recursion")
    cells = torch.arange(grid_size(lo), device=device)
    ll = score(healpix_grid(lo, dtype=dtype, device=device))
    leaf_levels, leaf_cells, leaf_ll = [], [], []
    for s in range(lo, hi):
        k = min(int(keep), len(cells))
        top = torch.topk(ll, k).indices  # same level: most mass = highest density
        refined = torch.zeros(len(cells), dtype=torch.bool, device=device)
        refined[top] = True
        leaf_levels.append(torch.full((int((~refined).sum()),), s, device=device))
        leaf_cells.append(cells[~refined])
        leaf_ll.append(ll[~refined])
        # the children 8i .. 8i+7 of the kept cells, at level s + 1
        cells = (8 * cells[top][:, None] + torch.arange(8, device=device)).reshape(-1)
        ll = score(grid_rotations(s + 1, cells, dtype=dtype).to(device))
    leaf_levels.append(torch.full((len(cells),), hi, device=device))
    leaf_cells.append(cells)
    leaf_ll.append(ll)
    return RotationDistribution._from_cells(torch.cat(leaf_levels), torch.cat(leaf_cells), torch.cat(leaf_ll),
                                            dtype)


def kl_divergence(p: RotationDistribution, q: RotationDistribution) -> float:
    """``KL(p || q) = sum_j P_j (log p_j - log q(R_j))`` over the cells of ``p``, in nats.

    With both on the same grid (the usual case: an exact answer and an approximation at one
    recursion) this is the discrete KL of the two mass vectors (the cells' volumes cancel); with
    ``q`` on another partition (e.g. coarse-to-fine), ``q`` is read at ``p``'s cells
    (:meth:`RotationDistribution.log_likelihood`) and the sum is a quadrature of the continuous KL.
    Cells where ``p`` has no mass count nothing; ``q`` without mass where ``p`` has some gives ``inf``.

    Example:
        >>> u = RotationDistribution.uniform(1)
        >>> ld = torch.zeros(576)
        >>> ld[:72] = 2.0
        >>> d = RotationDistribution.from_log_density(1, ld)
        >>> kl_divergence(d, d), round(kl_divergence(d, u), 4), round(kl_divergence(u, d), 4)
        (0.0, 0.44, 0.337)
    """
    if not (isinstance(p, RotationDistribution) and isinstance(q, RotationDistribution)):
        raise TypeError(f"p, q: expected two RotationDistributions, got {type(p).__name__} and "
                        f"{type(q).__name__}")
    same = p.recursion is not None and p.recursion == q.recursion and p.grid.device == q.grid.device
    mass = p.mass.to(torch.float64)
    keep = mass > 0  # only p's cells with mass count (and only they are read from q)
    log_q = q.log_density[keep] if same else q.log_likelihood(p.grid[keep].to(q.grid.dtype))
    diff = p.log_density.to(torch.float64)[keep] - log_q.to(torch.float64)
    kl = float((mass[keep] * diff).sum())
    return max(0.0, kl) if same else kl  # on one grid KL >= 0: a negative value is float rounding
