import math

import pytest
import torch

from kipode import so3
from kipode.approximations import (
    Approximation,
    Calibrated,
    Coupled,
    CropContext,
    EntropyWeighted,
    FromCallable,
    HeatmapTau,
    Independent,
    Robust,
    Tau,
    parse_approximation,
)
from kipode.likelihood import grid_log_likelihood, pose_log_likelihood
from tests.helpers import (
    BATCH_SHAPES,
    FLOAT_DTYPES,
    GEN,
    K_CROP,
    T_OBJ,
    object_keypoints,
    one_thread,  # noqa: F401  (autouse fixture: one intra-op thread)
    pose_log_heatmaps,
    smooth_random_log_heatmaps,
)

BUILT_INS = [Coupled(), Independent(), Tau(4), Robust(0.1), Calibrated(6.0), EntropyWeighted(), HeatmapTau()]


def _context(n=16, seed=0):
    return CropContext(smooth_random_log_heatmaps(n), object_keypoints(n), K_CROP)


@pytest.mark.parametrize("approx", BUILT_INS, ids=lambda a: a.name)
@pytest.mark.parametrize("batch", BATCH_SHAPES)
@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_every_built_in_maps_the_table_to_its_batch_shape(approx, batch, dtype):
    ctx = _context()
    table = -torch.rand(*batch, 16, generator=GEN(1), dtype=torch.float64).to(dtype) * 10
    out = approx(table, ctx)
    assert out.shape == batch and out.dtype == dtype and bool(torch.isfinite(out).all())


@pytest.mark.parametrize("approx", BUILT_INS, ids=lambda a: a.name)
def test_the_kernel_is_the_rule(approx):
    """What the engine runs (weights or a callable of the table) equals ``approx(table, context)``."""
    ctx = _context()
    table = -torch.rand(7, 16, generator=GEN(2), dtype=torch.float64) * 10
    kernel = approx.kernel(ctx)
    got = (table * kernel.to(table.dtype)).sum(-1) if isinstance(kernel, torch.Tensor) else kernel(table)
    torch.testing.assert_close(got, approx(table, ctx))


def test_the_named_ones_and_their_taus():
    table = torch.tensor([[-1.0, -3.0], [-2.0, -2.0]])
    torch.testing.assert_close(Coupled()(table), table.mean(-1))
    torch.testing.assert_close(Independent()(table), table.sum(-1))
    torch.testing.assert_close(Tau(4)(table), table.sum(-1) / 4)
    assert [a.name for a in (Coupled(), Independent(), Tau(2.5), Calibrated(9.0))] == \
        ["coupled", "independent", "tau=2.5", "calibrated"]
    assert Coupled().tau_for(16) == 16 and Independent().tau_for(16) == 1 and Tau(3).tau_for(16) == 3

    class Fit:
        tau_mean_ll = 7.5

    assert Calibrated(Fit()).tau == 7.5
    for bad in (0, -1.0, float("nan"), True, "x"):
        with pytest.raises(ValueError, match="approx"):
            Tau(bad)
        with pytest.raises(ValueError, match="approx"):
            Calibrated(bad)


def test_parsing_at_the_edge():
    assert parse_approximation("entropy") == EntropyWeighted()
    assert parse_approximation("heatmap-tau") == HeatmapTau()
    assert isinstance(parse_approximation(lambda t: t.mean(-1)), FromCallable)
    for bad in ("mixed", 0, None, object()):
        with pytest.raises(ValueError, match="approx"):
            parse_approximation(bad)


def test_a_callable_by_eight_is_tau_8_on_the_grid():
    h = smooth_random_log_heatmaps(16)
    kp = object_keypoints()
    R = so3.random_rotations(40, generator=GEN(3), dtype=torch.float64)
    kw = dict(translation_steps=3, translation_extent=0.002)
    want = grid_log_likelihood(h, kp, R, T_OBJ, K_CROP, approx=Tau(8), **kw)
    got = grid_log_likelihood(h, kp, R, T_OBJ, K_CROP, approx=lambda t: t.sum(-1) / 8, **kw)
    torch.testing.assert_close(got, want, atol=1e-9, rtol=0)


@pytest.mark.parametrize("approx", [EntropyWeighted(), HeatmapTau(), Robust(0.1)], ids=lambda a: a.name)
def test_per_crop_rules_on_the_grid_equal_every_pose_evaluated(approx):
    h = smooth_random_log_heatmaps(16)
    kp = object_keypoints()
    R = so3.random_rotations(30, generator=GEN(4), dtype=torch.float64)
    from kipode.likelihood import translation_grid

    fast = grid_log_likelihood(h, kp, R, T_OBJ, K_CROP, 3, 0.002, approx=approx, chunk_size=7)
    naive = torch.logsumexp(pose_log_likelihood(h, kp, R[:, None], translation_grid(T_OBJ, 3, 0.002), K_CROP,
                                                approx=approx), -1)
    torch.testing.assert_close(fast, naive, atol=1e-9, rtol=0)


def test_a_context_reading_rule_runs_eagerly_on_the_grid():
    class Peak(Approximation):
        name = "peak"

        def __call__(self, table, context):
            w = context.log_heatmaps.flatten(1).amax(-1).exp()
            return (table * (w / w.sum())).sum(-1)

    h = smooth_random_log_heatmaps(16)
    kp = object_keypoints()
    R = so3.random_rotations(20, generator=GEN(5), dtype=torch.float64)
    w = h.flatten(1).amax(-1).exp()
    weights = lambda t: (t * (w / w.sum())).sum(-1)  # noqa: E731 - the same rule, context-free
    kw = dict(translation_steps=3, translation_extent=0.002, compile=True)
    torch.testing.assert_close(grid_log_likelihood(h, kp, R, T_OBJ, K_CROP, approx=Peak(), **kw),
                               grid_log_likelihood(h, kp, R, T_OBJ, K_CROP, approx=weights, compile=False,
                                                   translation_steps=3, translation_extent=0.002))


def test_entropy_weights_favour_sharp_heatmaps_and_drop_invisible_keypoints():
    kp = object_keypoints()
    R0 = so3.random_rotations(1, generator=GEN(6), dtype=torch.float64)[0]
    h = pose_log_heatmaps(R0, kp, sigma=1.0)
    h[0] = torch.full_like(h[0], -math.log(h.shape[-1] ** 2))  # keypoint 0 uniform: no information
    w = EntropyWeighted().weights(CropContext(h))
    assert float(w[0]) == pytest.approx(0.0, abs=1e-6) and float(w.sum()) == pytest.approx(1.0)
    vis = torch.ones(16, dtype=torch.bool)
    vis[3] = False
    w = EntropyWeighted(tau=8).weights(CropContext(h, visibility=vis))
    assert float(w[3]) == 0.0 and float(w.sum()) == pytest.approx(2.0)


def test_heatmap_tau_runs_from_independent_to_coupled():
    kp = object_keypoints()
    R0 = so3.random_rotations(1, generator=GEN(7), dtype=torch.float64)[0]
    sharp = HeatmapTau(sigma=1.0).tau(CropContext(pose_log_heatmaps(R0, kp, sigma=1.0)))
    wide = HeatmapTau(sigma=1.0).tau(CropContext(pose_log_heatmaps(R0, kp, sigma=6.0)))
    assert 1.0 <= sharp < 1.5 < wide < 2 * 16 / 3
    assert HeatmapTau(dof=5).tau(CropContext(pose_log_heatmaps(R0, kp, sigma=6.0))) < wide
    with pytest.raises(ValueError, match="approx"):
        HeatmapTau(sigma=0)
