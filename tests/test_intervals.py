"""Bootstrap intervals (kipode.intervals): known answers, the normal theory, pairing, errors."""

import math

import numpy as np
import pytest

from kipode.intervals import (
    Interval,
    bootstrap_interval,
    grouped_mean_interval,
    paired_difference,
    resample_indices,
)


def test_constant_values_give_a_point_interval():
    iv = grouped_mean_interval({"a": [2.0] * 5, "b": [4.0] * 7})
    assert (iv.estimate, iv.lo, iv.hi) == (3.0, 3.0, 3.0)


def test_the_mean_over_groups_weights_groups_equally_and_pooled_weights_crops():
    values = {"a": [0.0], "b": [3.0, 3.0, 3.0]}
    assert grouped_mean_interval(values).estimate == 1.5
    assert grouped_mean_interval(values, pooled=True).estimate == 2.25


def test_half_width_matches_the_normal_theory():
    """For n draws of N(0, 1) the 95 % interval of the mean is about +-1.96 / sqrt(n)."""
    rng = np.random.default_rng(1)
    x = rng.normal(size=400)
    iv = grouped_mean_interval({"a": x})
    se = x.std(ddof=1) / math.sqrt(x.size)
    assert iv.lo < x.mean() < iv.hi
    assert (iv.hi - iv.lo) / 2 == pytest.approx(1.96 * se, rel=0.12)


def test_intervals_cover_the_true_mean_about_95_percent_of_the_time():
    rng = np.random.default_rng(2)
    hits = 0
    for k in range(200):
        x = {"a": rng.exponential(size=40), "b": 2 + rng.normal(size=25)}  # true mean over groups: 1.5
        iv = grouped_mean_interval(x, draws=400, seed=k)
        hits += iv.lo <= 1.5 <= iv.hi
    assert 0.88 <= hits / 200 <= 0.99


def test_the_generic_bootstrap_equals_the_vectorised_mean_on_the_same_draws():
    values = {"a": np.arange(6.0), "b": np.array([1.0, 5.0, 2.0])}
    fast = grouped_mean_interval(values, draws=300, seed=4)
    slow = bootstrap_interval({g: len(v) for g, v in values.items()},
                              lambda idx: np.mean([values[g][i].mean() for g, i in idx.items()]),
                              draws=300, seed=4)
    assert (slow.estimate, slow.lo, slow.hi) == pytest.approx((fast.estimate, fast.lo, fast.hi), abs=1e-12)


def test_resampling_is_seeded_and_within_groups():
    a = resample_indices({"x": 5, "y": 3}, draws=50, seed=7)
    b = resample_indices({"x": 5, "y": 3}, draws=50, seed=7)
    assert all(np.array_equal(a[g], b[g]) for g in a)
    assert a["x"].shape == (50, 5) and a["y"].max() <= 2 and a["y"].min() >= 0


def test_pairing_removes_the_variation_the_crops_share():
    rng = np.random.default_rng(3)
    shared = {"a": rng.normal(scale=5.0, size=30), "b": rng.normal(scale=5.0, size=30)}
    better = {g: v + 0.1 + rng.normal(scale=0.01, size=v.size) for g, v in shared.items()}
    diff = paired_difference(better, shared)
    assert diff.excludes_zero and diff.lo > 0.09 and diff.hi < 0.11
    unpaired = grouped_mean_interval(better).lo - grouped_mean_interval(shared).hi
    assert unpaired < 0  # the two intervals overlap: only the paired one shows the difference
    same = paired_difference(shared, shared)
    assert (same.estimate, same.lo, same.hi) == (0.0, 0.0, 0.0) and not same.excludes_zero


def test_interval_formats_and_serialises():
    iv = Interval(3.0612, 2.981, 3.1449)
    assert f"{iv:.2f}" == "3.06 [2.98, 3.14]" and iv.to_json() == [2.981, 3.1449]
    assert Interval(-0.2, -0.5, 0.1).excludes_zero is False and Interval(-0.2, -0.5, -0.1).excludes_zero


@pytest.mark.parametrize("values, match", [
    ({}, "non-empty mapping"),
    ({"a": []}, r"values_by_group\['a'\]: need a non-empty"),
    ({"a": [1.0, float("nan")]}, r"values_by_group\['a'\]: 1 values are not finite"),
])
def test_bad_values_are_named(values, match):
    with pytest.raises(ValueError, match=match):
        grouped_mean_interval(values)


def test_unpairable_crops_and_bad_levels_are_refused():
    with pytest.raises(ValueError, match="same crops"):
        paired_difference({"a": [1.0, 2.0]}, {"a": [1.0]})
    with pytest.raises(ValueError, match="same groups"):
        paired_difference({"a": [1.0]}, {"b": [1.0]})
    with pytest.raises(ValueError, match="level"):
        grouped_mean_interval({"a": [1.0]}, level=95)
    with pytest.raises(ValueError, match="sizes"):
        bootstrap_interval({"a": 0}, lambda idx: 0.0)


def test_paired_from_json_reads_two_evaluations_on_the_same_crops():
    from kipode.metrics import paired_from_json

    a = {"crops": {"box": {"log_likelihood": [1.0, 2.0, 3.0]}, "mug": {"log_likelihood": [0.0, 0.0]}}}
    b = {"crops": {"box": {"log_likelihood": [0.0, 1.0, 2.0]}, "mug": {"log_likelihood": [0.0, 0.0]}}}
    d = paired_from_json(a, b)
    assert d["mean"] == 0.5 and d["objects"]["box"] == {"mean": 1.0, "ci": [1.0, 1.0]}
    with pytest.raises(ValueError, match="--crops"):
        paired_from_json({"mean_ll": 1.0}, b)
