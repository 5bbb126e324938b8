"""Approximations side by side: one set of cached heatmaps, re-scored by each, against an exact answer.

The scheme. The heatmaps of a case are computed once (an :class:`kipode.cases.EvalCase` holds
them: the network ran once per crop, or an oracle drew them), and every approximation re-scores
them with the paper's protocol (:func:`kipode.evaluate.rotation_distribution_for`): the rotation
distribution on the HEALPix grid, its log density at the truth (meanLL), its spread and the
randomised credible mass of the truth (coverage of the 0.5 / 0.9 / 0.95 regions). Where the exact
distribution of a case is known -- the pose-uncertain oracle's law (:mod:`kipode.oracle`) -- each
approximation also gets ``KL(exact || approximation)`` on the same grid
(:func:`kipode.distribution.kl_divergence`), and the exact answer is scored as a reference row
(calibrated by construction: its coverage is nominal up to the grid and the sampling).

Summaries follow the paper's rules: meanLL, spread and KL are averaged per object, then over the
objects (each object counts once); coverage pools the images. Each approximation's tie-breaking
draws use a generator seeded with ``seed``, so the first approximation's numbers are exactly those
of :func:`kipode.evaluate.evaluate_cases`.

Approximations are :class:`kipode.approximations.Approximation` objects (or what
:func:`kipode.approximations.parse_approximation` reads: names, taus, plain callables); a per-crop
rule sees each case's :class:`kipode.approximations.CropContext`. ``"calibrated"`` is a tau fitted
by :func:`kipode.calibration.fit_tau` on ``calibration_cases`` (validation crops, disjoint from
the test cases): :class:`kipode.approximations.Calibrated` of that fit.

Example:
    >>> import torch
    >>> from kipode.cases import EvalCase
    >>> h = torch.full((3, 8, 8), -torch.log(torch.tensor(64.0)))  # uniform heatmaps
    >>> kp = torch.tensor([[0.01, 0.0, 0.0], [0.0, 0.01, 0.0], [0.0, 0.0, 0.01]])
    >>> K = torch.tensor([[80.0, 0.0, 3.5], [0.0, 80.0, 3.5], [0.0, 0.0, 1.0]])
    >>> t = torch.tensor([0.0, 0.0, 0.5])
    >>> case = EvalCase("box", h, kp, K, t, torch.eye(3), t)
    >>> res = compare_approximations([case], ["coupled", 4.0], recursion=0, translation_steps=1,
    ...                              progress=False)
    >>> {name: round(v["mean_ll"], 4) for name, v in res.to_json()["approximations"].items()}
    {'coupled': -2.2895, 'tau=4': -2.2895}
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import torch
from tqdm.auto import tqdm

from kipode.approximations import Calibrated, parse_approximation
from kipode.calibration import DEFAULT_LEVELS, TauFit, check_levels, fit_tau, level_key, skip_credible_draws
from kipode.distributed import shard as shard_of
from kipode.distribution import LOG_UNIFORM, RotationDistribution, kl_divergence
from kipode.evaluate import (
    DENSE_MAX_RECURSION,
    EvalCase,
    EvaluationResult,
    ObjectResult,
    rotation_distribution_for,
    upper_bound,
)
from kipode.metrics import paired_mean_ll, result_fields
from kipode.so3 import check_recursion, grid_size

__all__ = ["CALIBRATED", "ApproximationComparison", "compare_approximations", "named_approximations"]

#: The name of the fitted tau among the approximations of :func:`compare_approximations`.
CALIBRATED = "calibrated"


def _mean(values) -> float | None:
    values = list(values)
    return sum(values) / len(values) if values else None


@dataclass
class ApproximationComparison:
    """The outcome of :func:`compare_approximations`.

    Attributes:
        recursion: the HEALPix level of the grid.
        levels: the credible levels of the coverage.
        results: approximation name -> its :class:`kipode.evaluate.EvaluationResult`, in the
            order given (per object: log-likelihoods, spreads, credible masses, ...).
        kl: approximation name -> object -> ``KL(exact || approximation)`` of each image (nats);
            empty without an exact answer.
        taus: approximation name -> its tau (a number tau or the calibrated one), else ``None``.
        exact: the exact answer scored by the same protocol, or ``None``.
        calibration: the :class:`kipode.calibration.TauFit` behind ``"calibrated"``, or ``None``.
        calibration_cases: how many validation cases the calibrated tau was fitted on (0: none).
        seconds: wall-clock time of the distributions.
    """

    recursion: int
    levels: tuple[float, ...] = DEFAULT_LEVELS
    results: dict[str, EvaluationResult] = field(default_factory=dict)
    kl: dict[str, dict[str, list[float]]] = field(default_factory=dict)
    taus: dict[str, float | None] = field(default_factory=dict)
    exact: EvaluationResult | None = None
    calibration: TauFit | None = None
    calibration_cases: int = 0
    seconds: float = 0.0

    @property
    def names(self) -> list[str]:
        """The approximations' names, in the order given."""
        return list(self.results)

    def kl_to_exact(self, name: str, obj: str | None = None) -> float | None:
        """Mean ``KL(exact || name)``: over the images of ``obj``, or (``None``) over the objects' means."""
        per = self.kl.get(name) or {}
        if obj is not None:
            return _mean(per.get(obj, []))
        return _mean(v for v in (_mean(x) for x in per.values()) if v is not None)

    def _fields(self, res: EvaluationResult, name: str | None, crops: bool) -> dict:
        out = result_fields(res, crops=crops)
        if name is not None:
            out["kl_to_exact"] = self.kl_to_exact(name)
            out["tau"] = self.taus.get(name)
            for obj, fields in out["objects"].items():
                fields["kl_to_exact"] = self.kl_to_exact(name, obj)
                fields["tau"] = self.taus.get(name)
        return out

    def paired(self) -> dict:
        """``{"A - B": {"mean", "ci"}}``: every pair of approximations' meanLL difference on these
        crops with its paired 95 % interval (:func:`kipode.metrics.paired_mean_ll`)."""
        return paired_mean_ll(self.results)

    def to_json(self, *, crops: bool = False) -> dict:
        """``{"recursion", "uniform_ll", "upper_bound", "approximations": {name: {"mean_ll", "mean_ll_ci",
        "coverage": {"0.5", "0.9", "0.95"}, "coverage_ci", "spread_deg", "spread_deg_ci", "kl_to_exact",
        "tau", "objects": {object: {...the same fields}}}}, "paired": {"A - B": {"mean", "ci"}},
        "exact": {the fields of kipode.metrics.result_fields} or null, "calibration": {"tau_mean_ll",
        "tau_coverage", "n_cases", ...} or null}``; ``kl_to_exact`` is null without an exact answer,
        ``tau`` null for the approximations without one; ``crops=True`` adds each result's ``"crops"``."""
        return {
            "recursion": int(self.recursion),
            "uniform_ll": float(LOG_UNIFORM),
            "upper_bound": float(upper_bound(self.recursion)),
            "approximations": {name: self._fields(res, name, crops) for name, res in self.results.items()},
            "paired": self.paired(),
            "exact": self._fields(self.exact, None, crops) if self.exact is not None else None,
            "calibration": self.calibration.to_json() if self.calibration is not None else None,
        }

    def table(self) -> str:
        """Plain text: per object, a row per approximation (and the exact answer); then all objects."""
        rows = [(self._label(name), res, name) for name, res in self.results.items()]
        if self.exact is not None:
            rows.append(("exact", self.exact, None))
        width = max(13, *(len(label) + 2 for label, _, _ in rows))
        cov_head = "".join(f"  cov{level_key(a):<5}" for a in self.levels)
        has_kl = any(self.kl.values())
        lines = [f"HEALPix recursion {self.recursion} (M = {grid_size(self.recursion)}); uniform "
                 f"{LOG_UNIFORM:.3f}, upper bound {upper_bound(self.recursion):.3f}"
                 + ("; KL(exact || approximation) in nats" if has_kl else ""),
                 f"{'object':<12}{'approximation':<{width}}{'n':>4}{'meanLL':>9}{'spread_deg':>11}{cov_head}"
                 + (f"{'KL':>9}" if has_kl else "") + "   meanLL 95 % interval"]

        def line(first: str, label: str, res, name, n: int, obj: str | None) -> str:
            if obj is not None:  # one object's ObjectResult
                cov, spread = res.coverage(self.levels), res.spread_deg
            else:  # an EvaluationResult: all objects
                cov, spread = res.coverage(), _mean(o.spread_deg for o in res.objects.values())
            text = (f"{first:<12}{label:<{width}}{n:>4}{res.mean_ll:9.3f}{spread:11.1f}"
                    + "".join(f"  {c:8.2f}" for c in cov.values()))
            if has_kl:
                kl = self.kl_to_exact(name, obj) if name is not None else None
                text += f"{kl:9.3f}" if kl is not None else f"{'-':>9}"
            iv = res.mean_ll_interval()
            return text + f"   [{iv.lo:.2f}, {iv.hi:.2f}]"

        objects = list(rows[0][1].objects)
        for obj in objects:
            for k, (label, res, name) in enumerate(rows):
                o = res.objects[obj]
                lines.append(line(obj if k == 0 else "", label, o, name, o.n, obj))
        n_all = sum(o.n for o in rows[0][1].objects.values())
        for k, (label, res, name) in enumerate(rows):
            lines.append(line("all objects" if k == 0 else "", label, res, name, n_all, None))
        if len(self.results) > 1:  # a difference is a finding only when its paired interval excludes 0
            lines.append("paired differences of meanLL on the same crops, with their 95 % intervals:")
            for pair, d in self.paired().items():
                lo, hi = d["ci"]
                lines.append(f"  {pair:<{2 * width + 3}}{d['mean']:+8.3f}   [{lo:+.2f}, {hi:+.2f}]")
        if self.calibration is not None:
            fit = self.calibration
            lines.append(f"calibrated: tau {fit.tau_mean_ll:.3g} (meanLL-optimal, used; coverage-matching "
                         f"tau {fit.tau_coverage:.3g}), fitted on {fit.n_cases} validation cases disjoint "
                         "from the test cases")
        return "\n".join(lines)

    def _label(self, name: str) -> str:
        tau = self.taus.get(name)
        return f"{name} (tau={tau:.3g})" if name == CALIBRATED and tau is not None else name

    @classmethod
    def merged(cls, parts: Sequence[ApproximationComparison]) -> ApproximationComparison:
        """The comparison of all the cases from those of its shards, given in shard order
        (:func:`compare_approximations` with ``shard=(rank, world)`` for every rank): each object's
        per-image numbers are the shards' joined in order, so the result equals the unsharded one.
        The calibration and the taus are the first part's (every shard fits the same); ``seconds``
        is the slowest shard's."""
        if not parts:
            raise ValueError("parts: empty; give the shards' comparisons in shard order")
        first = parts[0]
        seconds = max(p.seconds for p in parts)
        out = dataclasses.replace(first, results={}, kl={}, taus=dict(first.taus), seconds=seconds)

        def join(results: Sequence[EvaluationResult]) -> EvaluationResult:
            res = dataclasses.replace(results[0], objects={}, seconds=seconds)
            for part in results:
                for name, o in part.objects.items():
                    into = res.objects.setdefault(name, ObjectResult(name))
                    for f in dataclasses.fields(ObjectResult):
                        if isinstance(getattr(o, f.name), list):
                            getattr(into, f.name).extend(getattr(o, f.name))
            return res

        for name in first.results:
            out.results[name] = join([p.results[name] for p in parts])
            out.kl[name] = {}
            for p in parts:
                for obj, values in p.kl.get(name, {}).items():
                    out.kl[name].setdefault(obj, []).extend(values)
        if first.exact is not None:
            out.exact = join([p.exact for p in parts])
        return out


def _exact_distribution(exact, i: int, case: EvalCase, recursion: int) -> RotationDistribution:
    if callable(exact) and not isinstance(exact, (Sequence, Mapping)):
        item = exact(case, recursion)
    else:
        try:
            item = exact[i]
        except (KeyError, IndexError) as err:
            raise ValueError(f"exact: no exact answer for case {i} (give one per case, in the cases' "
                             "order)") from err
    if not isinstance(item, RotationDistribution) and callable(getattr(item, "distribution", None)):
        item = item.distribution(recursion)  # a law, e.g. kipode.oracle.TangentGaussian
    if not isinstance(item, RotationDistribution):
        raise ValueError(f"exact: case {i} gave {type(item).__name__}; expected a RotationDistribution or "
                         "a law with .distribution(recursion)")
    if item.recursion != recursion:
        raise ValueError(f"exact: case {i}'s exact distribution is on recursion {item.recursion}, the "
                         f"comparison on {recursion}; give it on the comparison's grid")
    return item


def named_approximations(approximations) -> dict[str, object]:
    """Name -> approximation object, in the order given; ``"calibrated"`` stays a name to be fitted.

    The one reading of a list of approximations (:func:`compare_approximations` and the command
    line's ``--approx``): each is read by :func:`kipode.approximations.parse_approximation` and
    named by its ``name``.

    Raises:
        ValueError: an empty list, a bad approximation (naming ``approx``) or one given twice.

    Example:
        >>> list(named_approximations(["coupled", "tau=4", "calibrated"]))
        ['coupled', 'tau=4', 'calibrated']
    """
    if isinstance(approximations, str) or callable(approximations):
        approximations = [approximations]
    if len(approximations) == 0:
        raise ValueError("approximations: empty, give at least one")
    named: dict[str, object] = {}
    for a in approximations:
        if isinstance(a, str) and a.strip().lower() == CALIBRATED:
            name, spec = CALIBRATED, CALIBRATED
        else:
            spec = parse_approximation(a)
            name = spec.name
        if name in named:
            raise ValueError(f"approx: {name!r} is given twice; each approximation once")
        named[name] = spec
    return named


def compare_approximations(
    cases: Sequence[EvalCase],
    approximations: Sequence = ("coupled", "independent"),
    *,
    recursion: int = 2,
    exact=None,
    calibration_cases: Sequence[EvalCase] | None = None,
    taus: Sequence[float] | None = None,
    levels: Sequence[float] = DEFAULT_LEVELS,
    seed: int = 0,
    dense_max: int = DENSE_MAX_RECURSION,
    true_position: bool = False,
    translation_steps: int = 11,
    progress: bool = True,
    shard: tuple[int, int] | None = None,
) -> ApproximationComparison:
    """Score several approximations on the same cases (heatmaps computed once), beside an exact answer.

    Args:
        cases: the test crops (:class:`kipode.cases.EvalCase`).
        approximations: :class:`kipode.approximations.Approximation` objects, or what
            :func:`kipode.approximations.parse_approximation` reads (``"coupled"``, a tau,
            ``"robust"``, a callable), and ``"calibrated"``.
        recursion: HEALPix level of the grid (coarse-to-fine above ``dense_max``).
        exact: ``None``, or the exact answer of each case: a sequence (or a mapping by case index)
            of :class:`kipode.distribution.RotationDistribution` on this recursion's grid or of
            laws with ``.distribution(recursion)`` (:func:`kipode.oracle.pose_uncertain_oracle`'s),
            or a callable ``exact(case, recursion) -> RotationDistribution``.
        calibration_cases: the validation crops ``"calibrated"`` fits its tau on (disjoint from
            ``cases``).
        taus: the grid of :func:`kipode.calibration.fit_tau` (default: 1 to N, 3 per octave).
        levels: credible levels of the coverage.
        seed: seed of the tie-breaking draws (the same for each approximation).
        dense_max: highest level computed densely.
        true_position: centre the translation grid on the true position.
        translation_steps: translation grid points per image axis (the paper: 11).
        progress: show tqdm bars.
        shard: ``(rank, world)``: score only block ``rank`` of ``world`` contiguous blocks of the
            cases (:func:`kipode.distributed.shard`), drawing past the other cases' tie-breaks, so
            that :meth:`ApproximationComparison.merged` of all the blocks is the unsharded result
            (``evaluate`` under torchrun). The calibration is fitted in full by every shard.

    Returns:
        An :class:`ApproximationComparison` (``.table()``, ``.to_json()``).

    Raises:
        ValueError: no cases or approximations, a bad or repeated approximation (naming
            ``approx``), ``"calibrated"`` without ``calibration_cases`` or with cases shared
            with ``cases``, or a bad ``exact``.
    """
    if len(cases) == 0:
        raise ValueError("cases: empty, nothing to compare")
    recursion = check_recursion(recursion)
    lv = check_levels(levels)
    named = named_approximations(approximations)
    if exact is not None and isinstance(exact, Sequence) and len(exact) != len(cases):
        raise ValueError(f"exact: {len(exact)} exact answers for {len(cases)} cases; give one per case")
    out = ApproximationComparison(recursion=recursion, levels=lv)
    specs: dict[str, object] = {}
    for name, spec in named.items():
        if name == CALIBRATED and isinstance(spec, Calibrated):  # fitted already, on other crops: as given
            tau = spec.tau
            fit = spec.fit if hasattr(spec.fit, "tau_mean_ll") else None
            out.calibration, out.calibration_cases = fit, int(getattr(fit, "n_cases", 0) or 0)
        elif name == CALIBRATED:
            if not calibration_cases:
                raise ValueError("calibration_cases: 'calibrated' fits its tau on validation crops; pass "
                                 "calibration_cases (disjoint from cases)")
            shared = {id(c) for c in cases} & {id(c) for c in calibration_cases}
            if shared:
                raise ValueError(f"calibration_cases: {len(shared)} of them are also test cases; fit tau on "
                                 "validation crops disjoint from the test crops")
            fit = fit_tau(calibration_cases, taus=taus, recursion=recursion, levels=lv, seed=seed,
                          true_position=true_position, translation_steps=translation_steps, progress=progress)
            spec = Calibrated(fit)
            tau = spec.tau
            out.calibration, out.calibration_cases = fit, len(calibration_cases)
        else:  # the tau it carries, where it has one (Tau, a Robust with a tau); else null
            tau = getattr(spec, "tau", None)
            tau = float(tau) if isinstance(tau, (int, float)) and not isinstance(tau, bool) else None
        specs[name] = spec
        out.taus[name] = tau
        out.results[name] = EvaluationResult(recursion=recursion, approx=spec, levels=lv)
        out.kl[name] = {}
    gens = {name: torch.Generator().manual_seed(int(seed)) for name in specs}
    exact_gen = torch.Generator().manual_seed(int(seed))
    if exact is not None:
        out.exact = EvaluationResult(recursion=recursion, approx="exact", levels=lv)
    start = time.perf_counter()
    bar = tqdm(list(enumerate(cases)), desc=f"approximations (recursion {recursion}, {len(specs)} of them)",
               disable=not progress, unit="img", file=sys.stderr)
    block = range(len(cases)) if shard is None else shard_of(len(cases), *shard)
    for i, case in bar:
        if i not in block:  # another process's case: its draws, not its work
            for gen in [*gens.values(), *([exact_gen] if exact is not None else [])]:
                skip_credible_draws(case.R, gen)
            continue
        ref = _exact_distribution(exact, i, case, recursion) if exact is not None else None
        if ref is not None:
            out.exact.objects.setdefault(case.name, ObjectResult(case.name)).add(ref, case, exact_gen)
        for name, spec in specs.items():
            dist = rotation_distribution_for(case, recursion, spec, dense_max=dense_max,
                                             true_position=true_position, translation_steps=translation_steps)
            o = out.results[name].objects.setdefault(case.name, ObjectResult(case.name))
            o.add(dist, case, gens[name])
            if ref is not None:
                out.kl[name].setdefault(case.name, []).append(kl_divergence(ref, dist))
    out.seconds = time.perf_counter() - start
    for res in out.results.values():
        res.seconds = out.seconds
    return out

