import math
import warnings

import pytest
import torch

from kipode import ShapeError, so3
from kipode import _kernels as kernels
from kipode import likelihood as lk
from kipode.approximations import Coupled, FromCallable, Independent, Robust, Tau, parse_approximation
from kipode.camera import project, transform_points
from kipode.likelihood import (
    MIN_LOG_PROB,
    grid_log_likelihood,
    out_of_crop_floor,
    per_keypoint_log_likelihood,
    pose_log_likelihood,
    translation_grid,
    translation_offsets,
)
from tests.helpers import (
    BATCH_SHAPES,
    FLOAT_DTYPES,
    GEN,
    K_CROP,
    R_CROP,
    T_OBJ,
    object_keypoints,
    one_thread,  # noqa: F401  (autouse fixture: one intra-op thread)
    pose_log_heatmaps,
    smooth_random_log_heatmaps,
)


def reference_per_keypoint(h, kp, R, t, K, interpolation="bilinear"):
    """An independent implementation: project with kipode.camera, read with ``grid_sample``.

    ``align_corners=True`` puts -1 and 1 on the centres of the outer pixels and ``border``
    padding clamps to them: exactly the module's rule inside the crop. Outside the crop: the floor.
    """
    n, r, _ = h.shape
    floor = h.reshape(n, -1).amin(-1).clamp(min=MIN_LOG_PROB)
    X = transform_points(R, t, kp)  # (B, N, 3)
    uv = project(X, K)  # (B, N, 2)
    grid = (uv / (r - 1) * 2 - 1).permute(1, 0, 2)[:, :, None, :]  # (N, B, 1, 2)
    table = torch.maximum(h, floor[:, None, None])[:, None]  # (N, 1, r, r)
    val = torch.nn.functional.grid_sample(table, grid, mode=interpolation, padding_mode="border",
                                          align_corners=True)[:, 0, :, 0].T  # (B, N)
    inside = ((uv >= -0.5) & (uv <= r - 0.5)).all(-1)
    return torch.where(inside, val, floor)


def random_poses(n, seed, dtype=torch.float64, spread=0.01):
    g = GEN(seed)
    R = so3.random_rotations(n, generator=g, dtype=dtype)
    t = T_OBJ.to(dtype) + spread * torch.randn(n, 3, generator=g, dtype=dtype)
    return R, t


@pytest.mark.parametrize("interpolation", ["bilinear", "nearest"])
@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_per_keypoint_matches_grid_sample_reference(interpolation, dtype):
    h = smooth_random_log_heatmaps(16, dtype=dtype)
    kp = object_keypoints().to(dtype)
    R, t = random_poses(300, seed=1, dtype=dtype, spread=0.03)  # some keypoints leave the crop
    got = per_keypoint_log_likelihood(h, kp, R, t, K_CROP.to(dtype), interpolation=interpolation)
    want = reference_per_keypoint(h, kp, R, t, K_CROP.to(dtype), interpolation)
    assert got.shape == (300, 16) and got.dtype == dtype
    tol = 1e-4 if dtype == torch.float32 else 1e-9
    torch.testing.assert_close(got, want, atol=tol, rtol=0)
    floor = out_of_crop_floor(h)
    outside = got == floor
    assert 0 < int(outside.sum()) < got.numel()  # the test really has both cases


def test_bilinear_reads_pixels_and_interpolates_logs():
    """At a pixel centre the value is the pixel's; halfway between two pixels, the mean of their logs."""
    h = smooth_random_log_heatmaps(1, r=8)
    K = torch.tensor([[100.0, 0, 0], [0, 100.0, 0], [0, 0, 1]], dtype=torch.float64)
    # keypoint at the origin, t puts it at pixel (u, v) = 100 * (x, y) for z = 1
    for u, v in [(3.0, 5.0), (3.5, 5.0), (3.0, 5.5), (3.25, 5.75)]:
        t = torch.tensor([u / 100, v / 100, 1.0], dtype=torch.float64)
        got = float(per_keypoint_log_likelihood(h, torch.zeros(1, 3, dtype=torch.float64), torch.eye(3,
                    dtype=torch.float64), t, K)[0])
        u0, v0, a, b = int(u), int(v), u - int(u), v - int(v)
        H = h[0]
        want = ((1 - a) * (1 - b) * H[v0, u0] + a * (1 - b) * H[v0, u0 + 1] + (1 - a) * b * H[v0 + 1, u0]
                + a * b * H[v0 + 1, u0 + 1])
        assert got == pytest.approx(float(want), abs=1e-12)


def test_out_of_crop_floor_is_the_least_likely_pixel():
    h = smooth_random_log_heatmaps(2, r=8)
    K = torch.tensor([[100.0, 0, 3.5], [0, 100.0, 3.5], [0, 0, 1]], dtype=torch.float64)
    kp = torch.tensor([[0.0, 0.0, 0.0], [0.05, 0.0, 0.0]], dtype=torch.float64)  # 2nd at u = 8.5: outside
    val = per_keypoint_log_likelihood(h, kp, torch.eye(3, dtype=torch.float64),
                                      torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), K)
    assert float(val[1]) == float(h[1].min())
    assert float(val[0]) > float(h[0].min())
    # the crop's border: u = 7.49 is inside (reads the edge column), u = 7.51 outside
    for du, inside in [(0.0399, True), (0.0401, False)]:
        kp2 = torch.tensor([[du, 0.0, 0.0]], dtype=torch.float64)
        v = per_keypoint_log_likelihood(h[:1], kp2, torch.eye(3, dtype=torch.float64),
                                        torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), K)
        assert (float(v) == float(h[0].min())) != inside


def test_minus_inf_pixels_and_far_keypoints_give_finite_values():
    h = pose_log_heatmaps(torch.eye(3, dtype=torch.float64), object_keypoints(), sigma=1.0)
    h = torch.where(h < -300, torch.tensor(-math.inf, dtype=h.dtype), h)  # zero probability far away
    assert bool(torch.isinf(h).any())
    R, t = random_poses(200, seed=2, spread=0.05)
    val = per_keypoint_log_likelihood(h, object_keypoints(), R, t, K_CROP)
    assert bool(torch.isfinite(val).all()) and float(val.min()) >= MIN_LOG_PROB
    ll = pose_log_likelihood(h, object_keypoints(), R, t, K_CROP, approx="independent")
    assert bool(torch.isfinite(ll).all())
    torch.testing.assert_close(out_of_crop_floor(h), torch.full((16,), MIN_LOG_PROB, dtype=h.dtype))


def test_approximations_scale_the_summed_log():
    h = smooth_random_log_heatmaps(16)
    kp = object_keypoints()
    R, t = random_poses(50, seed=3)
    per = per_keypoint_log_likelihood(h, kp, R, t, K_CROP)
    ind = pose_log_likelihood(h, kp, R, t, K_CROP, approx="independent")
    torch.testing.assert_close(ind, per.sum(-1))  # Eq. 4
    coupled = pose_log_likelihood(h, kp, R, t, K_CROP, approx="coupled")
    torch.testing.assert_close(coupled, per.mean(-1))  # Eq. 6
    torch.testing.assert_close(pose_log_likelihood(h, kp, R, t, K_CROP, approx=4.0), ind / 4)
    torch.testing.assert_close(pose_log_likelihood(h, kp, R, t, K_CROP, approx=1), ind)
    torch.testing.assert_close(pose_log_likelihood(h, kp, R, t, K_CROP, approx=16.0),
                               pose_log_likelihood(h, kp, R, t, K_CROP))
    assert Coupled().tau_for(16) == 16.0 and Independent().tau_for(16) == 1.0


def test_true_pose_is_most_likely_under_perfect_heatmaps():
    kp = object_keypoints()
    R0 = so3.random_rotations(1, generator=GEN(4), dtype=torch.float64)[0]
    h = pose_log_heatmaps(R0, kp, sigma=1.5)
    small = so3.rotvec_to_rotmat(0.05 * torch.randn(100, 3, generator=GEN(5), dtype=torch.float64))
    ll = pose_log_likelihood(h, kp, torch.cat([R0[None], R0 @ small]), T_OBJ, K_CROP)
    assert int(ll.argmax()) == 0


@pytest.mark.parametrize("batch", BATCH_SHAPES)
def test_batch_shapes_broadcast(batch):
    h = smooth_random_log_heatmaps(16)
    kp = object_keypoints()
    n = math.prod(batch)
    R, t = random_poses(max(n, 5), seed=6)
    R = R[:n].reshape(*batch, 3, 3)
    assert pose_log_likelihood(h, kp, R, T_OBJ, K_CROP).shape == batch
    assert per_keypoint_log_likelihood(h, kp, R, T_OBJ, K_CROP).shape == (*batch, 16)
    # one rotation, many translations
    assert pose_log_likelihood(h, kp, torch.eye(3), t[:5], K_CROP).shape == (5,)
    flat = pose_log_likelihood(h, kp, R.reshape(-1, 3, 3), T_OBJ, K_CROP)
    torch.testing.assert_close(pose_log_likelihood(h, kp, R, T_OBJ, K_CROP).reshape(-1), flat)


def test_dtype_follows_heatmaps():
    h = smooth_random_log_heatmaps(16, dtype=torch.float32)
    out = pose_log_likelihood(h, object_keypoints(), torch.eye(3), T_OBJ.float(), K_CROP)
    assert out.dtype == torch.float32
    # float64 poses promote the computation
    assert pose_log_likelihood(h, object_keypoints(), torch.eye(3), T_OBJ, K_CROP).dtype == torch.float64
    out64 = pose_log_likelihood(h.double(), object_keypoints(), torch.eye(3), T_OBJ, K_CROP)
    assert out64.dtype == torch.float64
    assert float(out) == pytest.approx(float(out64), abs=1e-4)


def test_gradient_with_respect_to_translation():
    h = smooth_random_log_heatmaps(16)
    kp = object_keypoints()
    R = so3.random_rotations(1, generator=GEN(7), dtype=torch.float64)[0]
    t = (T_OBJ + torch.tensor([0.001, -0.002, 0.0], dtype=torch.float64)).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda t: pose_log_likelihood(h, kp, R, t, K_CROP), (t,))


@pytest.mark.parametrize("interpolation", ["bilinear", "nearest"])
@pytest.mark.parametrize("approx", ["coupled", "independent", 3.0])
def test_grid_path_equals_every_pose_evaluated(interpolation, approx):
    """The separable, chunked engine equals logsumexp over the explicit translation grid."""
    h = smooth_random_log_heatmaps(16)
    kp = object_keypoints()
    R = so3.random_rotations(700, generator=GEN(8), dtype=torch.float64)
    t_est = T_OBJ + torch.tensor([0.002, -0.001, 0.01], dtype=torch.float64)
    fast = grid_log_likelihood(h, kp, R, t_est, K_CROP, 5, 0.004, approx, interpolation, chunk_size=97)
    tg = translation_grid(t_est, 5, 0.004)  # (25, 3)
    naive = torch.logsumexp(pose_log_likelihood(h, kp, R[:, None], tg, K_CROP, approx, interpolation), -1)
    torch.testing.assert_close(fast, naive, atol=1e-9, rtol=0)
    # float32 agrees with float64 to 1e-4
    fast32 = grid_log_likelihood(h.float(), kp, R.float(), t_est, K_CROP, 5, 0.004, approx, interpolation)
    assert fast32.dtype == torch.float32
    assert float((fast32.double() - naive).abs().max()) < 1e-4


def test_grid_path_with_skew_falls_back_to_every_pose():
    h = smooth_random_log_heatmaps(16)
    kp = object_keypoints()
    K = K_CROP.clone()
    K[0, 1] = 3.0
    R = so3.random_rotations(40, generator=GEN(9), dtype=torch.float64)
    got = grid_log_likelihood(h, kp, R, T_OBJ, K, 3, 0.002)
    want = torch.logsumexp(pose_log_likelihood(h, kp, R[:, None], translation_grid(T_OBJ, 3, 0.002), K), -1)
    torch.testing.assert_close(got, want)


def test_translation_grid_layout():
    off = translation_offsets(11, 0.010, dtype=torch.float64)
    torch.testing.assert_close(off, torch.arange(-5, 6, dtype=torch.float64) * 1e-3)
    tg = translation_grid(T_OBJ, 11, 0.010)
    assert tg.shape == (121, 3)
    torch.testing.assert_close(tg[12] - T_OBJ, torch.tensor([-0.004, -0.004, 0.0], dtype=torch.float64))
    assert bool((tg[:, 2] == T_OBJ[2]).all())
    torch.testing.assert_close(translation_grid(T_OBJ, 1, 0.01), T_OBJ[None])


def test_compile_failure_falls_back_to_eager(monkeypatch):
    h = smooth_random_log_heatmaps(4, r=16)
    kp = object_keypoints(4)
    K = torch.tensor([[60.0, 0, 7.5], [0, 60.0, 7.5], [0, 0, 1]], dtype=torch.float64)
    R = so3.random_rotations(10, generator=GEN(10), dtype=torch.float64)

    def broken(*args):
        raise RuntimeError("no compiler here")

    monkeypatch.setattr(kernels, "compiled_chunk", lambda device_type, key=None: broken)
    with pytest.warns(RuntimeWarning, match="eager"):
        got = grid_log_likelihood(h, kp, R, T_OBJ, K, 3, 0.002, compile=True)
    kernels._COMPILE_FAILED.discard("cpu")
    torch.testing.assert_close(got, grid_log_likelihood(h, kp, R, T_OBJ, K, 3, 0.002, compile=False))


@pytest.mark.parametrize("bilinear", [True, False])
def test_fused_stage_equals_eager_stage(bilinear):
    """The stage written for torch.compile computes what the eager stage does (checked eagerly)."""
    h = smooth_random_log_heatmaps(16)
    kp = object_keypoints()
    tables = kernels.lookup_tables(h, lk.out_of_crop_floor(h), torch.float64)
    R = so3.random_rotations(30, generator=GEN(12), dtype=torch.float64)
    off = translation_offsets(5, 0.004, dtype=torch.float64)
    K = K_CROP
    t0 = T_OBJ + torch.tensor([0.0, 0.0, 0.2], dtype=torch.float64)  # some keypoints leave the crop
    idx = kernels.grid_indices(R, kp, t0, off, K[0, 0], K[1, 1], K[0, 2], K[1, 2], R_CROP, bilinear)
    inv_tau = torch.tensor(1 / 16, dtype=torch.float64)
    t4 = torch.stack(tables, -1)
    views = tuple(t4[:, c] for c in range(4))  # the layout the compiled path uses
    fused = kernels.reduce_fused(*idx, *views, inv_tau)
    torch.testing.assert_close(fused, kernels.reduce_eager(*idx, *tables, inv_tau))


def test_compile_switch(monkeypatch):
    monkeypatch.setenv("KIPODE_COMPILE", "0")
    assert not kernels.use_compile(None, 10**9)
    monkeypatch.setenv("KIPODE_COMPILE", "1")
    assert kernels.use_compile(None, 10)
    monkeypatch.delenv("KIPODE_COMPILE")
    big = kernels.AUTO_COMPILE_POSES
    assert kernels.use_compile(None, big) and not kernels.use_compile(None, big - 1)
    # the engine reads no test or quick-mode switch: only the caller's argument and KIPODE_COMPILE
    for quick in ("0", "1"):
        monkeypatch.setenv("KIPODE_QUICK", quick)
        assert kernels.use_compile(None, big)
    assert kernels.use_compile(True, 1) and not kernels.use_compile(False, 10**9)


def test_bad_input_is_named():
    h = smooth_random_log_heatmaps(16)
    kp = object_keypoints()
    R, t = torch.eye(3), T_OBJ
    with pytest.raises(ShapeError, match="log_heatmaps"):
        pose_log_likelihood(h[0], kp, R, t, K_CROP)
    with pytest.raises(ShapeError, match="log_heatmaps"):
        pose_log_likelihood(h[:, :, :-1], kp, R, t, K_CROP)
    with pytest.raises(ShapeError, match="keypoints"):
        pose_log_likelihood(h, kp[:5], R, t, K_CROP)
    with pytest.raises(ShapeError, match="R"):
        pose_log_likelihood(h, kp, torch.eye(2), t, K_CROP)
    with pytest.raises(ShapeError, match="t"):
        pose_log_likelihood(h, kp, R, t[:2], K_CROP)
    nan = h.clone()
    nan[3, 2, 2] = math.nan
    with pytest.raises(ValueError, match="log_heatmaps: contains 1 NaN"):
        pose_log_likelihood(nan, kp, R, t, K_CROP)
    dead = h.clone()
    dead[5] = -math.inf
    with pytest.raises(ValueError, match=r"channel\(s\) \[5\] are -inf everywhere"):
        pose_log_likelihood(dead, kp, R, t, K_CROP)
    with pytest.raises(ValueError, match="channel 0 is not normalised"):
        pose_log_likelihood(h + 1.0, kp, R, t, K_CROP)
    with pytest.raises(ValueError, match="K"):
        pose_log_likelihood(h, kp, R, t, torch.zeros(3, 3))
    with pytest.raises(ValueError, match="depth"):
        pose_log_likelihood(h, kp, R, torch.tensor([0.0, 0.0, -0.5]), K_CROP)
    with pytest.raises(ValueError, match="t_est"):
        grid_log_likelihood(h, kp, R, torch.tensor([0.0, 0.0, 0.03]), K_CROP)
    with pytest.raises(ValueError, match="approx"):
        pose_log_likelihood(h, kp, R, t, K_CROP, approx="joint")
    with pytest.raises(ValueError, match="approx"):
        pose_log_likelihood(h, kp, R, t, K_CROP, approx=-1.0)
    with pytest.raises(ValueError, match="approx"):
        pose_log_likelihood(h, kp, R, t, K_CROP, approx=True)
    with pytest.raises(ValueError, match="interpolation"):
        pose_log_likelihood(h, kp, R, t, K_CROP, interpolation="cubic")
    with pytest.raises(ValueError, match="translation_steps"):
        grid_log_likelihood(h, kp, R, t, K_CROP, translation_steps=0)
    with pytest.raises(ValueError, match="chunk_size"):
        grid_log_likelihood(h, kp, R, t, K_CROP, chunk_size=0)


def test_uniform_heatmaps_give_uniform_values():
    n, r = 16, R_CROP
    h = torch.full((n, r, r), -math.log(r * r), dtype=torch.float64)
    R, t = random_poses(20, seed=11)
    torch.testing.assert_close(per_keypoint_log_likelihood(h, object_keypoints(), R, t, K_CROP),
                               torch.full((20, n), -math.log(r * r), dtype=torch.float64))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning on the plain eager path
        g = grid_log_likelihood(h, object_keypoints(), R, T_OBJ, K_CROP, 3, 0.002)
    torch.testing.assert_close(g, torch.full((20,), -math.log(r * r) + math.log(9), dtype=torch.float64))


def test_one_parser_of_approximations():
    """``approximations.parse_approximation`` is the one reader: every spelling of a tau gives the
    same Tau, and the engine and the evaluation accept the same set with the same error type."""
    assert parse_approximation("coupled") == Coupled()
    assert parse_approximation(" Independent ") == Independent()
    assert parse_approximation("4") == parse_approximation("tau=4") == parse_approximation(4) == Tau(4)
    assert parse_approximation("8").name == "tau=8" and parse_approximation("coupled").name == "coupled"
    a = Tau(8)
    assert parse_approximation(a) is a  # objects pass through: parsed once, at the edge
    for bad in ("mixed", "0", "tau=-1", float("nan"), True, None):
        with pytest.raises(ValueError, match="approx"):
            parse_approximation(bad)


# ----------------------------------------------------------------------------- callable approximations


def coupled_by_hand(log_p):
    return log_p.mean(-1)


def independent_by_hand(log_p):
    return log_p.sum(-1)


def tau4_by_hand(log_p):
    return log_p.sum(-1) / 4.0


BY_HAND = [("coupled", coupled_by_hand), ("independent", independent_by_hand), (4.0, tau4_by_hand)]


@pytest.mark.parametrize("batch", BATCH_SHAPES)
@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
@pytest.mark.parametrize(("builtin", "by_hand"), BY_HAND, ids=["coupled", "independent", "tau4"])
def test_a_callable_equal_to_a_builtin_gives_its_pose_log_likelihood(batch, dtype, builtin, by_hand):
    h = smooth_random_log_heatmaps(16, dtype=dtype)
    kp = object_keypoints().to(dtype)
    n = math.prod(batch)
    R, t = random_poses(max(n, 1), seed=20, dtype=dtype)
    R, t = R[:n].reshape(*batch, 3, 3), t[:n].reshape(*batch, 3)
    want = pose_log_likelihood(h, kp, R, t, K_CROP.to(dtype), approx=builtin)
    got = pose_log_likelihood(h, kp, R, t, K_CROP.to(dtype), approx=by_hand)
    assert got.shape == batch and got.dtype == dtype
    torch.testing.assert_close(got, want)


@pytest.mark.parametrize("batch", BATCH_SHAPES)
@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
@pytest.mark.parametrize(("builtin", "by_hand"), BY_HAND, ids=["coupled", "independent", "tau4"])
def test_a_callable_equal_to_a_builtin_gives_its_grid_log_likelihood(batch, dtype, builtin, by_hand):
    h = smooth_random_log_heatmaps(16, dtype=dtype)
    kp = object_keypoints().to(dtype)
    n = math.prod(batch)
    R = so3.random_rotations(max(n, 1), generator=GEN(21), dtype=dtype)[:n].reshape(*batch, 3, 3)
    t_est = T_OBJ + torch.tensor([0.002, -0.001, 0.1], dtype=torch.float64)  # some keypoints leave the crop
    kw = dict(translation_steps=5, translation_extent=0.004, chunk_size=2)
    want = grid_log_likelihood(h, kp, R, t_est, K_CROP, approx=builtin, **kw)
    got = grid_log_likelihood(h, kp, R, t_est, K_CROP, approx=by_hand, **kw)
    assert got.shape == batch and got.dtype == want.dtype
    torch.testing.assert_close(got, want, atol=1e-5 if dtype == torch.float32 else 1e-12, rtol=0)


def test_a_callable_on_the_grid_equals_every_pose_evaluated_and_the_skew_path():
    h = smooth_random_log_heatmaps(16)
    kp = object_keypoints()
    R = so3.random_rotations(50, generator=GEN(22), dtype=torch.float64)
    rb = Robust(0.2)
    fast = grid_log_likelihood(h, kp, R, T_OBJ, K_CROP, 3, 0.002, approx=rb, chunk_size=7)
    naive = torch.logsumexp(pose_log_likelihood(h, kp, R[:, None], translation_grid(T_OBJ, 3, 0.002), K_CROP,
                                                approx=rb), -1)
    torch.testing.assert_close(fast, naive, atol=1e-9, rtol=0)
    K = K_CROP.clone()
    K[0, 1] = 2.0  # skew: the every-pose path, which binds the crop side too
    skew = grid_log_likelihood(h, kp, R, T_OBJ, K, 3, 0.002, approx=rb)
    want = torch.logsumexp(pose_log_likelihood(h, kp, R[:, None], translation_grid(T_OBJ, 3, 0.002), K,
                                               approx=rb), -1)
    torch.testing.assert_close(skew, want)


def test_the_compiled_path_runs_a_callable_like_the_builtin(recwarn):
    """A traceable callable is compiled with the gathers; an untraceable one warns and runs eagerly."""
    h = smooth_random_log_heatmaps(4, r=16)
    kp = object_keypoints(4)
    K = torch.tensor([[60.0, 0, 7.5], [0, 60.0, 7.5], [0, 0, 1]], dtype=torch.float64)
    R = so3.random_rotations(37, generator=GEN(23), dtype=torch.float64)
    want = grid_log_likelihood(h, kp, R, T_OBJ, K, 3, 0.002, compile=False)
    kw = dict(compile=True, chunk_size=16)
    got = grid_log_likelihood(h, kp, R, T_OBJ, K, 3, 0.002, approx=coupled_by_hand, **kw)
    torch.testing.assert_close(got, want, atol=1e-9, rtol=0)

    def untraceable(log_p):
        if bool(log_p.max() > 0):  # a branch on a value: torch.compile (fullgraph) cannot trace it
            raise AssertionError("log-probabilities are <= 0")
        return log_p.mean(-1)

    with pytest.warns(RuntimeWarning, match="untraceable"):
        got = grid_log_likelihood(h, kp, R, T_OBJ, K, 3, 0.002, approx=untraceable, **kw)
    torch.testing.assert_close(got, want, atol=1e-9, rtol=0)
    # the next call knows: eager at once, no second warning
    grid_log_likelihood(h, kp, R, T_OBJ, K, 3, 0.002, approx=untraceable, **kw)
    assert not [w for w in recwarn.list if "untraceable" in str(w.message)][1:]


def test_robust_formula_and_its_bound():
    log_p = torch.tensor([[-3.0, -4.0, -5.0, -200.0]], dtype=torch.float64)
    rb = Robust(0.1, r=32)
    want = torch.log(0.9 * log_p.exp() + 0.1 / 32**2).mean(-1)
    torch.testing.assert_close(rb(log_p), want)
    # one keypoint far off costs at most -log(eps / r^2) / N beyond the others
    assert float(rb(log_p)) >= float(rb(log_p[:, :3]) * 3 / 4) + math.log(0.1 / 32**2) / 4 - 1e-12
    torch.testing.assert_close(Robust(0.1, r=32, tau=2)(log_p), want * 4 / 2)
    # the engine binds the crop side: robust() on r x r heatmaps is robust(r=r)
    h = smooth_random_log_heatmaps(16)
    R, t = random_poses(10, seed=24)
    torch.testing.assert_close(pose_log_likelihood(h, object_keypoints(), R, t, K_CROP, approx="robust"),
                               pose_log_likelihood(h, object_keypoints(), R, t, K_CROP,
                                                   approx=Robust(r=R_CROP)))
    assert Robust().for_crop(64) == Robust(r=64) and Robust(r=8).for_crop(64).r == 8
    with pytest.raises(ValueError, match="approx: robust needs the crop side"):
        Robust()(log_p)
    for bad in (dict(eps=0.0), dict(eps=1.0), dict(eps=True), dict(r=1), dict(tau=0.0), dict(tau="x")):
        with pytest.raises(ValueError, match="approx"):
            Robust(**bad)


def test_robust_keeps_a_pose_that_one_wrong_keypoint_would_veto():
    kp = object_keypoints()
    R0 = so3.random_rotations(1, generator=GEN(25), dtype=torch.float64)[0]
    clean = pose_log_heatmaps(R0, kp, sigma=1.0)
    h = clean.clone()
    h[0] = torch.roll(h[0], shifts=(20, 20), dims=(0, 1))  # keypoint 0 confidently wrong
    near = R0 @ so3.rotvec_to_rotmat(0.3 * torch.randn(200, 3, generator=GEN(26), dtype=torch.float64))
    R = torch.cat([R0[None], near])
    robust = pose_log_likelihood(h, kp, R, T_OBJ, K_CROP, approx="robust")
    assert int(robust.argmax()) == 0  # the truth still wins
    # what the wrong keypoint costs the truth: about MIN_LOG_PROB / N under Eq. 6, at most
    # -log(eps / r^2) / N under the robust one
    cost = {a: float(pose_log_likelihood(clean, kp, R0, T_OBJ, K_CROP, approx=a)
                     - pose_log_likelihood(h, kp, R0, T_OBJ, K_CROP, approx=a))
            for a in ("coupled", "robust")}
    assert cost["coupled"] > 4.0 and 0 < cost["robust"] <= -math.log(0.1 / R_CROP**2) / 16


def test_approximation_labels_and_parsing_of_callables():
    assert parse_approximation(coupled_by_hand).name == "coupled_by_hand"
    assert parse_approximation(lambda p: p.sum(-1)).name == "<lambda>"

    class Named:
        name = "mine"

        def __call__(self, log_p):
            return log_p.mean(-1)

    named = Named()
    adapted = parse_approximation(named)
    assert isinstance(adapted, FromCallable) and adapted.name == "mine" and adapted.fn is named
    assert parse_approximation("robust").name == "robust" and Robust(0.05).name == "robust(eps=0.05)"
    assert parse_approximation(coupled_by_hand) == parse_approximation(coupled_by_hand)  # one compiled stage
    assert isinstance(parse_approximation("Robust"), Robust)
    with pytest.raises(ValueError, match="approx: 'calibrated' is a tau fitted on validation crops"):
        parse_approximation("calibrated")
    for bad in (object(), Named, [1.0], torch.tensor(2.0)):  # not callable, a class, a list, a tensor
        with pytest.raises(ValueError, match="approx"):
            parse_approximation(bad)


BAD_CALLABLES = [
    (lambda p: p, r"approx: the callable '<lambda>' mapped a table of shape .* to shape"),
    (lambda p: p.mean(-1, keepdim=True), "mapped a table"),
    (lambda p: p.mean(-1) * float("nan"), "returned .* NaN"),
    (lambda p: p.mean(-1) - float("inf"), "infinite values"),
    (lambda p: float(p.mean()), "returned float; expected a floating torch tensor"),
    (lambda p: p.mean(-1).long(), "expected a floating tensor"),
]


@pytest.mark.parametrize(("fn", "message"), BAD_CALLABLES,
                         ids=["same", "keepdim", "nan", "inf", "float", "long"])
def test_bad_callables_are_named(fn, message):
    h = smooth_random_log_heatmaps(16)
    kp = object_keypoints()
    R = so3.random_rotations(6, generator=GEN(27), dtype=torch.float64)
    with pytest.raises(ValueError, match=message):
        pose_log_likelihood(h, kp, R, T_OBJ, K_CROP, approx=fn)
    with pytest.raises(ValueError, match=message):
        grid_log_likelihood(h, kp, R, T_OBJ, K_CROP, 3, 0.002, approx=fn)
