import json
import math

import pytest
import torch

from kipode import ShapeError
from kipode.calibration import coverage, credible_mass_bounds, randomized_credible_mass
from kipode.evaluate import (
    UNIFORM_LL,
    EvalCase,
    approx_label,
    evaluate_cases,
    grid_size,
    mean_ll,
    mean_ll_over_objects,
    mean_ll_per_object,
    oracle_log_heatmaps,
    parse_approx,
    symmetric_mass,
    uniform_ll,
    upper_bound,
)
from tests.helpers import BATCH_SHAPES, FLOAT_DTYPES

# ----------------------------------------------------------------------------- pure metrics


def test_reference_values_match_the_paper():
    assert math.isclose(uniform_ll(), -2.2895, abs_tol=1e-4) and uniform_ll() == UNIFORM_LL
    assert [grid_size(s) for s in range(6)] == [72, 576, 4608, 36864, 294912, 2359296]
    assert [round(upper_bound(s), 1) for s in (2, 3, 4, 5)] == [6.1, 8.2, 10.3, 12.4]
    # each level adds log 8 nats
    assert math.isclose(upper_bound(4) - upper_bound(3), math.log(8))
    with pytest.raises(ValueError, match="recursion"):
        upper_bound(-1)
    with pytest.raises(ValueError, match="recursion"):
        upper_bound(2.0)


def test_mean_ll_averages_objects_equally():
    per = mean_ll_per_object({"box": [4.0, 6.0, 8.0], "bowl": [-1.0]})
    assert per == {"box": 6.0, "bowl": -1.0}
    # the dataset score weighs each object once, not each image
    assert mean_ll_over_objects(per) == 2.5
    assert mean_ll([1.0, 2.0]) == 1.5
    with pytest.raises(ValueError, match="empty"):
        mean_ll([])
    with pytest.raises(ValueError, match="finite"):
        mean_ll([1.0, float("-inf")])
    with pytest.raises(ValueError, match="empty"):
        mean_ll_over_objects({})


def test_coverage_counts_masses_at_or_below_each_level():
    c = torch.tensor([0.0, 0.5, 0.51, 0.9, 0.97, 1.0])
    assert coverage(c, (0.5, 0.9, 0.95)) == {0.5: 2 / 6, 0.9: 4 / 6, 0.95: 4 / 6}
    # uniform credible masses (what a calibrated method gives) cover each level in proportion
    u = torch.rand(20000, generator=torch.Generator().manual_seed(0))
    for a, f in coverage(u).items():
        assert abs(f - a) < 0.015
    with pytest.raises(ValueError, match="levels"):
        coverage(c, (0.5, 1.0))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        coverage([0.2, 1.5])
    with pytest.raises(ValueError, match="empty"):
        coverage([])
    with pytest.raises(ValueError, match="finite"):
        coverage([float("nan")])


def test_parse_approx():
    assert parse_approx("coupled") == "coupled" and parse_approx(" Independent ") == "independent"
    assert parse_approx("4") == 4.0 and parse_approx("tau=2.5") == 2.5 and parse_approx(3) == 3.0
    assert approx_label("8") == "tau=8" and approx_label("coupled") == "coupled"
    for bad in ("mixed", "0", "-1", float("nan"), True):
        with pytest.raises(ValueError, match="approx"):
            parse_approx(bad)


@pytest.mark.parametrize("batch", BATCH_SHAPES)
@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_oracle_heatmaps_are_normalised_gaussians(batch, dtype):
    g = torch.Generator().manual_seed(1)
    kp = torch.rand(*batch, 4, 2, generator=g, dtype=dtype) * 6 + 5
    h = oracle_log_heatmaps(kp, size=16, sigma=1.5)
    assert h.shape == (*batch, 4, 16, 16) and h.dtype == dtype
    assert torch.isfinite(h).all()
    torch.testing.assert_close(h.exp().sum((-1, -2)), torch.ones(*batch, 4, dtype=dtype))
    # the mean of the heatmap is the keypoint (it lies well inside the crop)
    p = h.exp()
    px = torch.arange(16, dtype=dtype)
    u = (p.sum(-2) * px).sum(-1)
    v = (p.sum(-1) * px).sum(-1)
    torch.testing.assert_close(torch.stack([u, v], -1), kp, atol=0.02, rtol=0)
    # log-ratio between two pixels is the Gaussian's exponent
    k0 = kp.reshape(-1, 4, 2)[0, 0]
    d0 = (0 - k0[0]) ** 2 + (0 - k0[1]) ** 2
    d1 = (5 - k0[0]) ** 2 + (3 - k0[1]) ** 2
    hf = h.reshape(-1, 4, 16, 16)[0, 0]
    assert math.isclose(float(hf[3, 5] - hf[0, 0]), float((d0 - d1) / (2 * 1.5**2)), rel_tol=1e-4)


def test_oracle_heatmaps_reject_bad_input():
    with pytest.raises(ShapeError, match="keypoints_2d"):
        oracle_log_heatmaps(torch.zeros(4, 3), size=8)
    with pytest.raises(ValueError, match="size"):
        oracle_log_heatmaps(torch.zeros(4, 2), size=0)
    with pytest.raises(ValueError, match="sigma"):
        oracle_log_heatmaps(torch.zeros(4, 2), size=8, sigma=0.0)
    with pytest.raises(ValueError, match="finite"):
        oracle_log_heatmaps(torch.full((4, 2), float("nan")), size=8)
