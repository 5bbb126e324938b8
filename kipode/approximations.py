"""Approximations of the keypoints' joint as values: ``approx(table, context)`` (Eq. 4, Eq. 6 and more).

The network gives the marginals ``p(k_i | I)``; Eq. 3 needs their joint. An approximation maps the
per-keypoint table ``table`` ``(..., N)`` of ``log p(k_theta,i | I)`` (one row per pose) to the
pose's unnormalised log-likelihood ``(...)``. Here every approximation is an object with a
``name`` (its label in tables and JSON), called as ``approx(table, context)``; ``context`` is the
:class:`CropContext` of the crop being scored (its log-heatmaps, keypoints, camera, symmetries and
visibility where known), so a rule may look at each crop.

The built-ins:

* :class:`Coupled` (Eq. 6): ``(1/N) sum_i log p_i``, the paper's conservative choice;
* :class:`Independent` (Eq. 4): ``sum_i log p_i``, the overconfident extreme;
* :class:`Tau`: ``(1/tau) sum_i log p_i`` for any ``tau > 0`` between them;
* :class:`Robust`: each heatmap mixed with a uniform outlier density, then the tau mean;
* :class:`Calibrated`: the tau fitted on validation crops (:func:`kipode.calibration.fit_tau`).

Two per-crop rules, examples of what the context allows (lesson 09 scores them):

* :class:`EntropyWeighted`: each keypoint's term weighted by how sharp its heatmap is;
* :class:`HeatmapTau`: a tau estimated per crop from its heatmaps, the 3-D version of lesson 02's
  P7 (the width of each heatmap beyond the training blur is pose uncertainty, shared by all
  keypoints; the Gaussian ``tau*`` of that coupling).

How the engine runs them (:meth:`Approximation.kernel`). Once per crop the engine asks the
approximation for its kernel: a tensor of weights ``w`` (0-d or ``(N,)``: the pose's value is
``sum_i w_i log p_i``), which runs in the fused, compiled built-in kernel; or a callable of the
table alone, compiled with the engine's gathers once per (equal) callable; by default the rule
bound to the crop, run eagerly. A plain ``(..., N) -> (...)`` callable is adapted once, at the
edge, by :func:`parse_approximation` (:class:`FromCallable`), and keeps the compiled path.

:func:`parse_approximation` is the one reader of the edges' spellings (``"coupled"``,
``"independent"``, ``"tau=8"``, ``8``, ``"robust"``, ``"entropy"``, ``"heatmap-tau"``, a callable);
everything below the edges takes approximation objects.

Example:
    >>> import torch
    >>> table = torch.tensor([[-1.0, -3.0], [-2.0, -2.0]])  # 2 poses, N = 2 keypoints
    >>> [a.name for a in map(parse_approximation, ["coupled", "independent", "tau=8", 2.5])]
    ['coupled', 'independent', 'tau=8', 'tau=2.5']
    >>> Coupled()(table), Independent()(table), Tau(4)(table)
    (tensor([-2., -2.]), tensor([-4., -4.]), tensor([-1., -1.]))
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import torch

from kipode._checks import as_tensor, is_positive_int

__all__ = [
    "NAMES",
    "CropContext",
    "Approximation",
    "Coupled",
    "Independent",
    "Tau",
    "Robust",
    "Calibrated",
    "FromCallable",
    "EntropyWeighted",
    "HeatmapTau",
    "parse_approximation",
    "check_output",
]


@dataclass(frozen=True, eq=False)
class CropContext:
    """What a per-crop rule may look at besides the table: the crop being scored.

    Attributes:
        log_heatmaps: ``(N, r, r)`` the crop's log-softmax heatmaps, ``[i, v, u]``.
        keypoints: ``(N, 3)`` the object's keypoints, metres, object frame (``None``: unknown).
        K: ``(3, 3)`` the crop camera (``None``: unknown).
        symmetries: ``(S, 3, 3)`` the object's symmetries, identity first (``None``: unknown).
        visibility: ``(N,)`` bool, each keypoint visible in the crop, where the data knows it, else ``None``.
        name: the object's name, where known.
    """

    log_heatmaps: torch.Tensor
    keypoints: torch.Tensor | None = None
    K: torch.Tensor | None = None
    symmetries: torch.Tensor | None = None
    visibility: torch.Tensor | None = None
    name: str | None = None

    @property
    def n_keypoints(self) -> int:
        """``N``."""
        return int(self.log_heatmaps.shape[0])

    @property
    def r(self) -> int:
        """The crop side in pixels."""
        return int(self.log_heatmaps.shape[-1])


def _positive_tau(value, what: str = "tau") -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"approx: {what} must be a positive number, got {type(value).__name__} {value!r}")
    tau = float(value)
    if not (math.isfinite(tau) and tau > 0):
        raise ValueError(f"approx: {what} must be a positive finite number (1 = independent, N = coupled), "
                         f"got {value!r}")
    return tau


class Approximation:
    """The protocol of an approximation: ``approx(table, context) -> (...)``, with a ``name``.

    ``table`` ``(..., N)`` holds ``log p(k_theta,i | I)`` for each pose (any batch dims in front);
    the result is the unnormalised log-likelihood ``(...)`` of each pose, in nats. Rules the engine
    relies on (and checks where it can: :func:`check_output`): the table's shape without its last
    dim; finite floating values; row-wise (a pose's value depends on its own row and the context
    only: the engine evaluates chunks such as ``(m, T_y, T_x, N)`` in no particular order); torch
    operations only, so that it runs under ``torch.compile`` where the engine compiles.

    Subclass it and write :meth:`__call__` (and a ``name``); write :meth:`kernel` too when the
    rule is linear in the table (weights: the fused compiled kernel) or does not read the context
    (a callable of the table: compiled once).

    Example:
        >>> class Sharpest(Approximation):  # a per-crop rule: the coupled mean of the 8 sharpest heatmaps
        ...     name = "sharpest-8"
        ...     def __call__(self, table, context):
        ...         peak = context.log_heatmaps.flatten(1).amax(-1)  # (N,)
        ...         keep = peak.topk(8).indices
        ...         return table[..., keep].mean(-1)
        >>> h = torch.log_softmax(torch.randn(16, 8, 8).flatten(1), -1).view(16, 8, 8)
        >>> Sharpest()(torch.zeros(5, 16), CropContext(h)).shape
        torch.Size([5])
    """

    name: str = "approximation"

    def __call__(self, table: torch.Tensor, context: CropContext | None = None) -> torch.Tensor:
        raise NotImplementedError(f"{type(self).__name__}: write __call__(table, context)")

    def kernel(self, context: CropContext) -> torch.Tensor | Callable:
        """How the engine runs this approximation on one crop.

        Returns:
            Weights ``w``, a 0-d or ``(N,)`` tensor: the pose's value is ``sum_i w_i table_i`` (the
            fused kernel, compiled where the engine compiles); or a callable of the table alone,
            compiled with the gathers once per equal callable (its ``compile`` attribute ``False``:
            run eagerly). By default: this rule bound to ``context``, run eagerly.
        """
        return _Bound(self, context)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r})"


@dataclass(frozen=True, eq=False)
class _Bound:
    """A context-reading rule bound to one crop: a callable of the table, run eagerly by the engine."""

    approx: Approximation
    context: CropContext
    compile = False  # a new one per crop: compiling each would cost more than it saves

    @property
    def name(self) -> str:
        return self.approx.name

    def __call__(self, table: torch.Tensor) -> torch.Tensor:
        return self.approx(table, self.context)


def _inv_tau(tau: float, context: CropContext) -> torch.Tensor:
    h = context.log_heatmaps
    return torch.tensor(1.0 / tau, dtype=h.dtype, device=h.device)


@dataclass(frozen=True, repr=False)
class Tau(Approximation):
    """``(1/tau) sum_i log p(k_theta,i | I)``: the tau family between Eq. 4 (tau = 1) and Eq. 6 (tau = N).

    Attributes:
        tau: the temperature, a positive number.

    Example:
        >>> Tau(8).name, Tau(8)(torch.full((3, 16), -2.0))
        ('tau=8', tensor([-4., -4., -4.]))
    """

    tau: float = 1.0

    def __post_init__(self):
        object.__setattr__(self, "tau", _positive_tau(self.tau))

    @property
    def name(self) -> str:
        return f"tau={self.tau:g}"

    def tau_for(self, n_keypoints: int) -> float:
        """The divisor of the summed terms for ``N`` keypoints (Tau's own)."""
        return self.tau

    def __call__(self, table, context=None):
        return table.sum(-1) / self.tau

    def kernel(self, context):
        return _inv_tau(self.tau_for(context.n_keypoints), context)

    def __repr__(self) -> str:
        return f"Tau({self.tau:g})"


@dataclass(frozen=True, repr=False)
class Coupled(Approximation):
    """Eq. 6, the paper's strong coupling: ``(1/N) sum_i log p(k_theta,i | I)`` (tau = N)."""

    name = "coupled"

    def tau_for(self, n_keypoints: int) -> float:
        return float(n_keypoints)

    def __call__(self, table, context=None):
        return table.sum(-1) / float(table.shape[-1])

    def kernel(self, context):
        return _inv_tau(self.tau_for(context.n_keypoints), context)

    def __repr__(self) -> str:
        return "Coupled()"


@dataclass(frozen=True, repr=False)
class Independent(Approximation):
    """Eq. 4, independence: ``sum_i log p(k_theta,i | I)`` (tau = 1)."""

    name = "independent"

    def tau_for(self, n_keypoints: int) -> float:
        return 1.0

    def __call__(self, table, context=None):
        return table.sum(-1) / 1.0

    def kernel(self, context):
        return _inv_tau(1.0, context)

    def __repr__(self) -> str:
        return "Independent()"


@dataclass(frozen=True, repr=False)
class Calibrated(Approximation):
    """The tau fitted on validation crops: :func:`kipode.calibration.fit_tau`'s meanLL-optimal tau.

    Attributes:
        fit: the fit (a :class:`kipode.calibration.TauFit`, whose ``tau_mean_ll`` is used) or a tau.

    Example:
        >>> c = Calibrated(10.0)
        >>> c.name, c.tau
        ('calibrated', 10.0)
    """

    fit: object = None
    name = "calibrated"

    def __post_init__(self):
        _positive_tau(getattr(self.fit, "tau_mean_ll", self.fit), "the calibrated tau")

    @property
    def tau(self) -> float:
        """The tau used."""
        return float(getattr(self.fit, "tau_mean_ll", self.fit))

    def tau_for(self, n_keypoints: int) -> float:
        return self.tau

    def __call__(self, table, context=None):
        return table.sum(-1) / self.tau

    def kernel(self, context):
        return _inv_tau(self.tau, context)

    def __repr__(self) -> str:
        return f"Calibrated(tau={self.tau:.4g})"


@dataclass(frozen=True, repr=False)
class Robust(Approximation):
    """Each heatmap mixed with a uniform outlier density, then the tau mean.

    ``log p = (1/tau) sum_i log((1 - eps) p(k_theta,i | I) + eps / r**2)``, with ``tau = N`` (the
    coupled mean of Eq. 6) unless given.

    Assumptions. With probability ``1 - eps`` a keypoint's heatmap is right; with probability
    ``eps`` it is an outlier (occluded, or confidently wrong) and says nothing: the keypoint's
    projection is then uniform over the ``r x r`` crop, whatever the pose; outliers are
    independent of each other and of the pose.

    Where it helps: occlusion and heatmaps that are confidently wrong. One keypoint far from its
    heatmap's mass costs at most ``-log(eps / r**2) / tau`` (0.66 nats at eps = 0.1, r = 64,
    tau = 16) instead of up to ``-MIN_LOG_PROB / tau`` (6.25 nats): it cannot veto the true pose
    alone. Where it hurts: the floor caps how sharp the distribution can be; on clean heatmaps (the
    oracles) that lowers meanLL and widens the spread, more so for large ``eps``.

    Attributes:
        eps: the outlier probability, in ``(0, 1)`` (default 0.1).
        r: the crop side in pixels (the uniform density is ``1 / r**2`` per pixel), or ``None``:
            the side of the crop scored (the context's).
        tau: the divisor of the summed terms; ``None`` is ``N`` (the coupled mean).

    Example:
        >>> log_p = torch.tensor([[-5.0, -5.0], [-5.0, -100.0]])  # 2 poses, 2 keypoints; one far off
        >>> rb = Robust(0.1, r=64)
        >>> rb.name, rb(log_p).round(decimals=3), log_p.mean(-1)  # robust, then coupled (Eq. 6)
        ('robust', tensor([-5.1010, -7.8610]), tensor([ -5.0000, -52.5000]))
    """

    eps: float = 0.1
    r: int | None = None
    tau: float | None = None

    def __post_init__(self):
        eps = self.eps
        if isinstance(eps, bool) or not isinstance(eps, (int, float, np.floating)) or not 0.0 < eps < 1.0:
            raise ValueError(f"approx: robust eps must be a probability in (0, 1), got {eps!r}")
        if self.r is not None and not (is_positive_int(self.r) and self.r >= 2):
            raise ValueError(f"approx: robust r must be the crop side (an int >= 2 pixels), got {self.r!r}")
        if self.tau is not None:
            object.__setattr__(self, "tau", _positive_tau(self.tau, "robust tau"))
        object.__setattr__(self, "eps", float(eps))

    @property
    def name(self) -> str:
        """``"robust"`` for the defaults, else ``"robust(eps=0.05)"`` and so on (no ``r``: the crop's)."""
        args = ([] if self.eps == 0.1 else [f"eps={self.eps:g}"]) + \
            ([] if self.tau is None else [f"tau={float(self.tau):g}"])
        return "robust" + (f"({', '.join(args)})" if args else "")

    def for_crop(self, r: int) -> Robust:
        """This approximation on heatmaps of side ``r``: ``r`` filled in unless it was given."""
        return self if self.r is not None else replace(self, r=int(r))

    def __call__(self, table, context=None):
        r = self.r if self.r is not None else (context.r if context is not None else None)
        if r is None:
            raise ValueError("approx: robust needs the crop side r for its uniform density: pass "
                             "Robust(r=...) or a context")
        log_keep = math.log1p(-self.eps)
        log_out = math.log(self.eps) - 2.0 * math.log(r)  # log(eps / r^2), per pixel
        # log((1 - eps) p + eps / r^2) = log_out + softplus(log(1 - eps) + log p - log_out): no overflow
        mixed = log_out + torch.nn.functional.softplus(table + (log_keep - log_out))
        tau = table.shape[-1] if self.tau is None else float(self.tau)
        return mixed.sum(-1) * (1.0 / tau)

    def kernel(self, context):
        return self.for_crop(context.r)  # equal for crops of one side: compiled once

    def __repr__(self) -> str:
        return f"Robust(eps={self.eps:g}, r={self.r!r}, tau={self.tau!r})"


class FromCallable(Approximation):
    """A plain ``(..., N) -> (...)`` callable as an approximation (adapted once, at the edge).

    Its ``name`` is the callable's ``name`` attribute or ``__name__``; the context is not passed
    to it, and it keeps the compiled path (compiled with the engine's gathers once per callable).
    A callable with a ``for_crop(r)`` method is bound to each crop's side first.

    Example:
        >>> def by_eight(table):
        ...     return table.sum(-1) / 8
        >>> a = parse_approximation(by_eight)
        >>> a.name, bool((a(torch.ones(2, 16)) == Tau(8)(torch.ones(2, 16))).all())
        ('by_eight', True)
    """

    def __init__(self, fn: Callable):
        if not callable(fn) or isinstance(fn, type):
            raise ValueError(f"approx: expected a callable mapping the table (..., N) to (...), got {fn!r}")
        self.fn = fn
        name = getattr(fn, "name", None)
        if not isinstance(name, str) or not name:
            name = getattr(fn, "__name__", None) or type(fn).__name__
        self.name = str(name)

    def __call__(self, table, context=None):
        fn = self.fn
        if context is not None and callable(getattr(fn, "for_crop", None)):
            fn = fn.for_crop(context.r)
        return fn(table)

    def kernel(self, context):
        bind = getattr(self.fn, "for_crop", None)
        return bind(context.r) if callable(bind) else self.fn

    def __eq__(self, other):
        return isinstance(other, FromCallable) and other.fn is self.fn

    def __hash__(self):
        return hash(("FromCallable", id(self.fn)))

    def __repr__(self) -> str:
        return f"FromCallable({self.name!r})"


def _heatmap_moments(context: CropContext) -> tuple[torch.Tensor, torch.Tensor]:
    """Each heatmap's entropy (nats) ``(N,)`` and per-axis variance of its pixel (px^2) ``(N,)``."""
    h = context.log_heatmaps.to(torch.float64)
    n, r, _ = h.shape
    p = h.exp()  # (N, r, r)
    entropy = -(p * h.clamp(min=-700.0)).flatten(1).sum(-1)  # 0 * -inf read as 0
    ar = torch.arange(r, dtype=torch.float64, device=h.device)
    pu, pv = p.sum(1), p.sum(2)  # (N, r): the marginals over columns u and rows v
    mu, mv = (pu * ar).sum(-1), (pv * ar).sum(-1)
    var = ((pu * (ar - mu[:, None]) ** 2).sum(-1) + (pv * (ar - mv[:, None]) ** 2).sum(-1)) / 2
    return entropy, var


def _visible(context: CropContext) -> torch.Tensor:
    vis = context.visibility
    n = context.n_keypoints
    if vis is None:
        return torch.ones(n, dtype=torch.bool, device=context.log_heatmaps.device)
    vis = as_tensor(vis, "visibility").to(torch.bool).reshape(-1)
    return vis if vis.any() else torch.ones(n, dtype=torch.bool, device=vis.device)


@dataclass(frozen=True, repr=False)
class EntropyWeighted(Approximation):
    """An entropy-weighted coupling: each keypoint's term weighted by how sharp its heatmap is.

    ``log p = (N / tau) sum_i w_i log p(k_theta,i | I)`` with ``w_i = s_i / sum_j s_j`` and
    ``s_i = log(r**2) - H_i`` the information of heatmap ``i`` over a uniform one (its entropy
    ``H_i`` in nats); ``tau = N`` (default) keeps Eq. 6's total weight 1. A keypoint whose
    heatmap is wide (occluded, ambiguous) counts little; a uniform heatmap counts nothing. Keypoints
    the context marks invisible get weight 0. Linear in the table, so it runs in the fused kernel.

    Attributes:
        tau: the overall temperature (``None``: ``N``, Eq. 6's scale).

    Example:
        >>> h = torch.full((2, 4, 4), -math.log(16.0))
        >>> h[0] = torch.log_softmax(torch.arange(16.0).mul(3), -1).view(4, 4)  # one sharp, one uniform
        >>> EntropyWeighted().kernel(CropContext(h)).round(decimals=4)  # all the weight on the sharp one
        tensor([1., 0.])
    """

    tau: float | None = None

    def __post_init__(self):
        if self.tau is not None:
            object.__setattr__(self, "tau", _positive_tau(self.tau))

    @property
    def name(self) -> str:
        return "entropy" if self.tau is None else f"entropy(tau={self.tau:g})"

    def weights(self, context: CropContext) -> torch.Tensor:
        """``(N,)`` the weights ``(N / tau) w_i``, in the heatmaps' dtype."""
        entropy, _ = _heatmap_moments(context)
        n, r = context.n_keypoints, context.r
        s = (2.0 * math.log(r) - entropy).clamp(min=0.0) * _visible(context)  # (N,) nats of information
        total = s.sum()
        w = s / total if float(total) > 0 else torch.full_like(s, 1.0 / n)  # all uniform: Eq. 6
        scale = 1.0 if self.tau is None else n / self.tau
        return (w * scale).to(context.log_heatmaps.dtype)

    def __call__(self, table, context):
        return (table * self.weights(context).to(table.dtype)).sum(-1)

    def kernel(self, context):
        return self.weights(context)

    def __repr__(self) -> str:
        return f"EntropyWeighted(tau={self.tau!r})"


@dataclass(frozen=True, repr=False)
class HeatmapTau(Approximation):
    """A tau estimated per crop from its heatmaps: the 3-D version of lesson 02's P7.

    A heatmap's spread has two parts: the blur a network is trained to (the targets' ``sigma``) and
    the pose uncertainty, which moves all keypoints together. The per-axis variance ``v_i`` of
    heatmap ``i`` beyond ``sigma**2`` is read as pose uncertainty ``a = mean_i max(v_i - sigma**2, 0)``
    (pixels squared, over the visible keypoints); the Gaussian ``tau*`` of lesson 02 (T2) for equal
    keypoints, ``(tau_max a + sigma**2) / (a + sigma**2)``, then runs from 1 (a certain pose,
    independent keypoints: Eq. 4) to ``tau_max = 2N / dof`` (all uncertainty shared: each 2-D
    keypoint pins 2 of the ``dof`` degrees of freedom). Assumptions: the extra width is shared
    pose uncertainty (occlusion and symmetries widen heatmaps too, and push tau up, the safe way);
    one tau for the whole crop.

    Attributes:
        sigma: the heatmaps' own blur in pixels (the training targets' sigma; the paper: 1).
        dof: the pose's degrees of freedom on the grid (3: rotations at a known position; 5 with
            the image-plane translations).

    Example:
        >>> h = torch.full((16, 32, 32), -math.log(32.0**2))  # uniform heatmaps: all pose uncertainty
        >>> round(HeatmapTau().tau(CropContext(h)), 2), round(2 * 16 / 3, 2)  # nearly 2N/3
        (10.55, 10.67)
    """

    sigma: float = 1.0
    dof: int = 3

    def __post_init__(self):
        _positive_tau(self.sigma, "heatmap-tau sigma")
        if not is_positive_int(self.dof):
            raise ValueError(f"approx: heatmap-tau dof must be a positive int, got {self.dof!r}")

    @property
    def name(self) -> str:
        args = ([] if self.sigma == 1.0 else [f"sigma={self.sigma:g}"]) + \
            ([] if self.dof == 3 else [f"dof={self.dof}"])
        return "heatmap-tau" + (f"({', '.join(args)})" if args else "")

    def tau(self, context: CropContext) -> float:
        """This crop's tau, in ``[1, max(1, 2N / dof)]``."""
        _, var = _heatmap_moments(context)
        vis = _visible(context)
        s2 = float(self.sigma) ** 2
        a = float((var - s2).clamp(min=0.0)[vis].mean())
        tau_max = max(1.0, 2.0 * context.n_keypoints / self.dof)
        return (tau_max * a + s2) / (a + s2)

    def __call__(self, table, context):
        return table.sum(-1) / self.tau(context)

    def kernel(self, context):
        return _inv_tau(self.tau(context), context)

    def __repr__(self) -> str:
        return f"HeatmapTau(sigma={self.sigma:g}, dof={self.dof})"


#: The spellings :func:`parse_approximation` reads as names.
NAMES = {"coupled": Coupled, "independent": Independent, "robust": Robust, "entropy": EntropyWeighted,
         "heatmap-tau": HeatmapTau}


def parse_approximation(value) -> Approximation:
    """Read an approximation at an edge (the command line, a notebook's convenience).

    ``"coupled"`` (Eq. 6), ``"independent"`` (Eq. 4), a number or a string holding one (``"4"``,
    ``"tau=4"``) is :class:`Tau`, ``"robust"`` :class:`Robust` ``()``, ``"entropy"``
    :class:`EntropyWeighted` ``()``, ``"heatmap-tau"`` :class:`HeatmapTau` ``()``; an
    :class:`Approximation` is returned as it is; any other callable ``(..., N) -> (...)`` is adapted
    (:class:`FromCallable`). Names are case-insensitive.

    Raises:
        ValueError: naming ``approx`` for anything else (an unknown name, a tau <= 0, NaN, a bool,
            an object that is not callable); ``"calibrated"`` says where its tau comes from.

    Example:
        >>> parse_approximation("coupled"), parse_approximation("tau=8"), parse_approximation(2.5)
        (Coupled(), Tau(8), Tau(2.5))
        >>> parse_approximation("robust")
        Robust(eps=0.1, r=None, tau=None)
    """
    if isinstance(value, Approximation):
        return value
    expected = (f"one of {sorted(NAMES)}, a positive number tau, 'tau=<number>' or a callable mapping the "
                "per-keypoint table (..., N) to (...)")
    if isinstance(value, str):
        text = value.strip().lower()
        if text in NAMES:
            return NAMES[text]()
        if text == "calibrated":
            raise ValueError("approx: 'calibrated' is a tau fitted on validation crops: pass "
                             "Calibrated(kipode.calibration.fit_tau(validation_cases)), or use "
                             "kipode.compare.compare_approximations(..., calibration_cases=...) or the "
                             "command line's --approx calibrated, which fit it for you")
        try:
            value = float(text.removeprefix("tau=").removeprefix("tau"))
        except ValueError as err:
            raise ValueError(f"approx: expected {expected}, got {value!r}") from err
    if callable(value) and not isinstance(value, type):
        return FromCallable(value)
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"approx: expected {expected}, got {type(value).__name__} {value!r}")
    return Tau(_positive_tau(value))


def check_output(value, table_shape, name: str) -> torch.Tensor:
    """Check what an approximation returned for a table of shape ``table_shape`` ``(..., N)``.

    Raises:
        ValueError: naming ``approx`` and the approximation, for a value that is not a floating
            tensor of the table's shape without its last dim, or that holds NaN or infinities.
    """
    want = tuple(table_shape[:-1])
    if not isinstance(value, torch.Tensor):
        raise ValueError(f"approx: the callable {name!r} returned {type(value).__name__}; expected a "
                         f"floating torch tensor of shape {want}")
    if tuple(value.shape) != want:
        raise ValueError(f"approx: the callable {name!r} mapped a table of shape {tuple(table_shape)} to "
                         f"shape {tuple(value.shape)}; expected {want} (the table's shape without its "
                         "last, keypoint, dim)")
    if not value.is_floating_point():
        raise ValueError(f"approx: the callable {name!r} returned {value.dtype}; expected a floating tensor")
    bad = ~torch.isfinite(value)
    if bool(bad.any()):
        raise ValueError(f"approx: the callable {name!r} returned {int(torch.isnan(value).sum())} NaN and "
                         f"{int(torch.isinf(value).sum())} infinite values; a pose's log-likelihood must "
                         "be finite")
    return value
