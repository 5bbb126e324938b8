"""kipode.compare: approximations side by side on the same heatmaps, against an exact answer.

Known answers: the first approximation's numbers are evaluate_cases' own; an "exact" answer that
is an approximation's own distribution has KL 0 to it; and on the pose-uncertain oracle (an exact
rotation law) the calibrated tau lies between Eq. 4 and Eq. 6 and holds the truth as often as it
claims to.
"""

from __future__ import annotations

import json
import math

import pytest
import torch

from kipode.approximations import Robust
from kipode.cases import EvalCase
from kipode.compare import ApproximationComparison, compare_approximations
from kipode.evaluate import evaluate_cases, rotation_distribution_for, uniform_ll
from kipode.oracle import centred_cases, oracle_log_heatmaps, pose_uncertain_oracle
from kipode.so3 import random_rotations
from tests.helpers import GEN, one_thread  # noqa: F401  (autouse fixture: one intra-op thread)

R_CROP = 48
K_CROP = torch.tensor([[300.0, 0.0, 23.5], [0.0, 300.0, 23.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
FIELDS = {"mean_ll", "mean_ll_ci", "coverage", "coverage_ci", "spread_deg", "spread_deg_ci", "kl_to_exact",
          "tau", "objects"}


def _cases(n_per_object=2, seed=0, names=("a", "b"), sigma=1.5):
    """Oracle cases around the true keypoints of random poses (no rendering)."""
    from kipode.camera import project, transform_points

    g = GEN(seed)
    out = []
    for name in names:
        kp = (torch.rand(8, 3, generator=g, dtype=torch.float64) - 0.5) * 0.08
        for R in random_rotations(n_per_object, generator=g, dtype=torch.float64):
            t = torch.tensor([0.0, 0.0, 0.5], dtype=torch.float64)
            h = oracle_log_heatmaps(project(transform_points(R, t, kp), K_CROP), R_CROP, sigma).float()
            out.append(EvalCase(name, h, kp, K_CROP, t + 0.002, R, t))
    return out


def _procedural_cases(n_per_object: int, seed: int, r: int = 48):
    """kipode's procedural objects (their 16 keypoints) at random rotations, centred in 48 px crops."""
    from kipode.keypoints import default_keypoints
    from kipode.objects import procedural_names

    return centred_cases(default_keypoints(), n_per_object, size=r, names=procedural_names(), seed=seed)


def test_the_table_and_the_json_schema():
    cases = _cases()
    res = compare_approximations(cases, ["coupled", "independent", 4.0, Robust(0.05)], recursion=1,
                                 translation_steps=3, progress=False)
    assert isinstance(res, ApproximationComparison)
    assert res.names == ["coupled", "independent", "tau=4", "robust(eps=0.05)"]
    js = res.to_json()
    json.loads(json.dumps(js))  # plain JSON
    assert set(js) == {"recursion", "uniform_ll", "upper_bound", "approximations", "paired", "exact",
                       "calibration"}
    assert js["exact"] is None and js["calibration"] is None and js["uniform_ll"] == uniform_ll()
    for name, v in js["approximations"].items():
        assert set(v) == FIELDS and set(v["coverage"]) == {"0.5", "0.9", "0.95"}
        assert v["kl_to_exact"] is None  # no exact answer
        assert v["tau"] == (4.0 if name == "tau=4" else None)
        assert list(v["objects"]) == ["a", "b"]
        for o in v["objects"].values():
            assert set(o) == FIELDS - {"objects"} | {"n"} and o["kl_to_exact"] is None
        # the dataset's score is the mean of the objects' scores
        assert v["mean_ll"] == pytest.approx(sum(o["mean_ll"] for o in v["objects"].values()) / 2)
    # the paired differences: every pair, on the same crops, each mean the difference of the meanLLs
    assert list(js["paired"])[:3] == ["coupled - independent", "coupled - tau=4",
                                      "coupled - robust(eps=0.05)"]
    assert len(js["paired"]) == 6
    for key, d in js["paired"].items():
        a, b = key.split(" - ")
        apx = js["approximations"]
        assert d["mean"] == pytest.approx(apx[a]["mean_ll"] - apx[b]["mean_ll"], abs=1e-9)
        assert d["ci"][0] <= d["mean"] <= d["ci"][1]
    table = res.table()
    assert all(name in table for name in res.names) and "all objects" in table and "KL" not in table
    # every row's meanLL beside its interval, and the paired differences as the JSON has them
    lo, hi = js["approximations"]["tau=4"]["mean_ll_ci"]
    assert "meanLL 95 % interval" in table and f"[{lo:.2f}, {hi:.2f}]" in table
    d = js["paired"]["coupled - tau=4"]
    assert f"{d['mean']:+8.3f}   [{d['ci'][0]:+.2f}, {d['ci'][1]:+.2f}]" in table


def test_each_approximation_scores_as_evaluate_cases_does():
    cases = _cases()
    res = compare_approximations(cases, ["independent", "coupled"], recursion=1, translation_steps=3,
                                 progress=False)
    for name in ("independent", "coupled"):
        alone = evaluate_cases(cases, recursion=1, approx=name, translation_steps=3, progress=False)
        assert res.results[name].to_json() == alone.to_json()


def test_kl_of_the_exact_answer_to_itself_is_zero():
    cases = _cases()

    def exact(case, recursion):  # the coupled distribution plays the exact answer
        return rotation_distribution_for(case, recursion, "coupled", translation_steps=3)

    res = compare_approximations(cases, ["coupled", "independent"], recursion=1, exact=exact,
                                 translation_steps=3, progress=False)
    assert all(v == 0.0 for per in res.kl["coupled"].values() for v in per)
    assert res.kl_to_exact("coupled") == 0.0 and res.kl_to_exact("independent") > 0.0
    js = res.to_json()
    assert js["approximations"]["coupled"]["kl_to_exact"] == 0.0
    assert js["exact"]["mean_ll"] == pytest.approx(js["approximations"]["coupled"]["mean_ll"])
    assert set(js["exact"]) == FIELDS - {"kl_to_exact", "tau"}
    # the same answers as a sequence, one per case
    seq = compare_approximations(cases, ["independent"], recursion=1, exact=[exact(c, 1) for c in cases],
                                 translation_steps=3, progress=False)
    assert seq.kl_to_exact("independent") == pytest.approx(res.kl_to_exact("independent"))
    assert "KL" in res.table() and "exact" in res.table()


def test_the_comparison_lives_above_the_protocol():
    """One direction: kipode.compare runs the protocol; the protocol forwards nothing up to it."""
    import kipode.evaluate

    assert not hasattr(kipode.evaluate, "compare_approximations")
    res = compare_approximations(_cases(1), ["coupled"], recursion=0, translation_steps=1, progress=False)
    assert res.names == ["coupled"]


def test_a_per_crop_rule_reads_the_context():
    """A user approximation that reads ``context.log_heatmaps`` runs in the comparison, and a user
    callable ``table.sum(-1) / 8`` gives Tau(8)'s results to 1e-5."""
    from kipode.approximations import Approximation, Tau

    seen = []

    class PeakWeighted(Approximation):
        name = "peak-weighted"

        def __call__(self, table, context):
            peak = context.log_heatmaps.flatten(1).amax(-1).exp()  # (N,) each heatmap's highest pixel
            seen.append(context.name)
            return (table * (peak / peak.sum())).sum(-1)

    def by_eight(table):
        return table.sum(-1) / 8

    cases = _cases(2)
    res = compare_approximations(cases, [Tau(8), by_eight, PeakWeighted()], recursion=1, translation_steps=3,
                                 progress=False).to_json()["approximations"]
    assert list(res) == ["tau=8", "by_eight", "peak-weighted"] and len(seen) == len(cases)
    assert abs(res["by_eight"]["mean_ll"] - res["tau=8"]["mean_ll"]) < 1e-5
    for obj, v in res["tau=8"]["objects"].items():
        assert abs(res["by_eight"]["objects"][obj]["mean_ll"] - v["mean_ll"]) < 1e-5


def test_bad_comparisons_are_named():
    cases = _cases(1)
    kw = dict(recursion=0, translation_steps=1, progress=False)
    with pytest.raises(ValueError, match="cases: empty"):
        compare_approximations([], ["coupled"], **kw)
    with pytest.raises(ValueError, match="approximations: empty"):
        compare_approximations(cases, [], **kw)
    with pytest.raises(ValueError, match="approx: 'tau=8' is given twice"):
        compare_approximations(cases, [8, "tau=8"], **kw)
    with pytest.raises(ValueError, match="approx"):
        compare_approximations(cases, ["joint"], **kw)
    with pytest.raises(ValueError, match="calibration_cases: 'calibrated' fits its tau"):
        compare_approximations(cases, ["calibrated"], **kw)
    with pytest.raises(ValueError, match="calibration_cases: 1 of them are also test cases"):
        compare_approximations(cases, ["calibrated"], calibration_cases=[cases[0]], **kw)
    with pytest.raises(ValueError, match="exact: 1 exact answers for 2 cases"):
        compare_approximations(cases, ["coupled"], exact=[None], **kw)
    with pytest.raises(ValueError, match="exact: case 0 gave"):
        compare_approximations(cases, ["coupled"], exact=[1.0, 2.0], **kw)
    d1 = rotation_distribution_for(cases[0], 1, translation_steps=1)
    with pytest.raises(ValueError, match="exact: case 0's exact distribution is on recursion 1"):
        compare_approximations(cases, ["coupled"], exact=[d1, d1], **kw)


def test_on_the_pose_uncertain_oracle_the_calibrated_tau_is_calibrated():
    """The issue's check: 10 degrees, recursion 2, KL to the exact answer for Eq. 4, Eq. 6, the
    calibrated tau and the robust one; the calibrated tau strictly between 1 and N = 16, fitted on
    other cases, and its 0.9 regions hold the truth 0.8-1.0 of the time (40 test crops)."""
    test, laws = pose_uncertain_oracle(_procedural_cases(8, seed=50), 10.0, samples=20000, seed=50)
    val, _ = pose_uncertain_oracle(_procedural_cases(3, seed=51), 10.0, samples=20000, seed=51)
    res = compare_approximations(test, ["coupled", "independent", "calibrated", "robust"], recursion=2,
                                 exact=laws, calibration_cases=val, translation_steps=1, progress=False)
    js = res.to_json()["approximations"]
    assert list(js) == ["coupled", "independent", "calibrated", "robust"]
    kl = {name: v["kl_to_exact"] for name, v in js.items()}
    assert all(v is not None and math.isfinite(v) and v > 0 for v in kl.values()), kl
    tau = js["calibrated"]["tau"]
    assert 1.0 < tau < 16.0 and tau == res.calibration.tau_mean_ll and res.calibration.n_cases == 15
    assert 0.8 <= js["calibrated"]["coverage"]["0.9"] <= 1.0
    # the calibrated tau is closer to the exact answer than both extremes; Eq. 4 is overconfident
    assert kl["calibrated"] < kl["coupled"] < kl["independent"]
    assert js["independent"]["coverage"]["0.9"] < 0.5
    # the exact answer is calibrated by construction and scores at least as well as any approximation
    exact = res.to_json()["exact"]
    assert abs(exact["coverage"]["0.9"] - 0.9) <= 0.1
    assert exact["mean_ll"] >= max(v["mean_ll"] for v in js.values()) - 0.05
    assert "calibrated (tau=" in res.table()


def test_shards_merged_in_order_are_the_unsharded_comparison():
    """What ``evaluate`` does under torchrun: each process scores its block of the cases, drawing past
    the others' tie-breaks; the blocks merged in order give the very numbers of one process."""
    test, laws = pose_uncertain_oracle(_procedural_cases(1, seed=60), 10.0, samples=2000, seed=60)
    val, _ = pose_uncertain_oracle(_procedural_cases(1, seed=61), 10.0, samples=2000, seed=61)
    kw = dict(recursion=1, exact=laws, calibration_cases=val, translation_steps=1, progress=False, seed=3)
    approx = ["coupled", 8.0, "calibrated"]
    whole = compare_approximations(test, approx, **kw)
    for world in (2, 3, 7):  # 7 > the 5 cases: some shards are empty
        parts = [compare_approximations(test, approx, shard=(rank, world), **kw) for rank in range(world)]
        assert sum(o.n for p in parts for o in p.results["coupled"].objects.values()) == len(test)
        merged = ApproximationComparison.merged(parts)
        assert merged.to_json() == whole.to_json(), world
        for name in whole.names:
            for obj, o in whole.results[name].objects.items():
                assert merged.results[name].objects[obj].credible_masses == o.credible_masses
    with pytest.raises(ValueError, match="parts: empty"):
        ApproximationComparison.merged([])


def test_a_calibrated_approximation_fitted_elsewhere_is_used_as_given():
    """Calibrated(fit) fitted on other crops (renders, say) needs no calibration_cases and scores as its
    tau."""
    from kipode.approximations import Calibrated, Tau

    cases = _cases()
    res = compare_approximations(cases, [Calibrated(4.0), Tau(4.0)], recursion=1, translation_steps=3,
                                 progress=False)
    assert res.taus["calibrated"] == 4.0
    assert res.results["calibrated"].mean_ll == pytest.approx(res.results["tau=4"].mean_ll, abs=1e-12)
