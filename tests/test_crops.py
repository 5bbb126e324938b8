"""Tests of kipode.data.crops and kipode.data.augment: the crop protocol, crop intrinsics, targets."""

from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch

from kipode.camera import crop_matrix, project
from kipode.data.augment import (
    coarse_dropout,
    colour_jitter,
    gaussian_blur,
    gaussian_noise,
    iso_noise,
    photometric,
    random_gamma,
)
from kipode.data.crops import (
    CropDataset,
    _warp,
    crop_box,
    crop_record,
    gaussian_heatmaps,
    gaussian_log_heatmaps,
    one_hot_heatmaps,
    target_entropy,
)
from kipode.data.synthetic import random_background, random_rotation
from kipode.keypoints import farthest_point_sampling
from kipode.objects import make_object
from kipode.rendering import render
from tests.helpers import BATCH_SHAPES, FLOAT_DTYPES

K = np.array([[1066.778, 0.0, 312.9869], [0.0, 1067.487, 241.3109], [0.0, 0.0, 1.0]])
MUG = make_object("mug")
KP = farthest_point_sampling(MUG.mesh, 16, seed=0)


def _scene(seed: int):
    rng = np.random.default_rng(seed)
    R = random_rotation(rng)
    t = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.08, 0.08), rng.uniform(0.5, 0.9)])
    bg = random_background(rng, 640, 480)
    return R, t, render(MUG.mesh, R, t, K, 640, 480, background=bg, seed=seed)


def _tight(kp2d: np.ndarray) -> np.ndarray:
    lo, hi = kp2d.min(0) - 0.5, kp2d.max(0) + 0.5
    return np.array([lo[0], lo[1], hi[0], hi[1]])


def test_crop_intrinsics_reproject_keypoints():
    R, t, out = _scene(0)
    for augment in (False, True):
        c = crop_record(out.rgb, K, R, t, KP, crop_size=64, seed=1, augment=augment)
        cam = KP.double() @ torch.from_numpy(R).T + torch.from_numpy(t)
        assert torch.allclose(project(cam, c["K"].double()), c["keypoints_2d"].double(), atol=1e-3)
        # ... and they equal the image projections mapped by the crop matrix (without augmentation).
        if not augment:
            A = crop_matrix(c["box"].double(), 64)
            uv = project(cam, torch.from_numpy(K))
            mapped = uv @ A[:2, :2].T + A[:2, 2]
            assert torch.allclose(mapped, c["keypoints_2d"].double(), atol=1e-3)


@pytest.mark.parametrize("augment", [False, True])
def test_crop_shows_the_object_where_the_crop_intrinsics_put_it(augment):
    # Crop an image of the object's mask, and render the object directly with the crop's
    # intrinsics: the two masks must agree (with augmentation: a rotating crop and its K).
    R, t, _ = _scene(2)
    full = render(MUG.mesh, R, t, K, 640, 480).mask.astype(np.uint8) * 255
    image = np.repeat(full[..., None], 3, axis=2)
    c = crop_record(image, K, R, t, KP, crop_size=64, seed=3, augment=augment, rotation_deg=30.0)
    cropped = c["image"].mean(0).numpy() > 0.5  # photometric changes keep a binary image near 0 / 1
    direct = render(MUG.mesh, R, t, c["K"].double().numpy(), 64, 64).mask
    iou = (cropped & direct).sum() / (cropped | direct).sum()
    assert iou > (0.9 if not augment else 0.8)


def test_protocol_box_size_shift_and_position_noise():
    R, t, out = _scene(4)
    cam = KP.double() @ torch.from_numpy(R).T + torch.from_numpy(t)
    tight = _tight(project(cam, torch.from_numpy(K)).numpy())
    side_t = max(tight[2] - tight[0], tight[3] - tight[1])
    sides, centres = [], []
    for s in range(60):
        c = crop_record(out.rgb, K, R, t, KP, crop_size=32, seed=s)
        box = c["box"].double().numpy()
        side = box[2] - box[0]
        assert side == pytest.approx(box[3] - box[1], rel=1e-6)  # square
        assert 1.2 * 0.95 - 1e-6 <= side / side_t <= 1.2 * 1.05 + 1e-6
        assert box[0] <= tight[0] + 1e-4 and box[1] <= tight[1] + 1e-4  # the tight box stays inside
        assert box[2] >= tight[2] - 1e-4 and box[3] >= tight[3] - 1e-4
        noise = c["t_est"].double().numpy() - t
        assert np.abs(noise).max() <= 0.010 + 1e-6
        sides.append(side / side_t)
        centres.append((box[:2] + box[2:]) / 2)
    assert max(sides) - min(sides) > 0.08  # the jitter really spans about +-5 %
    assert np.ptp(np.array(centres), axis=0).min() > 0.1 * (1.2 - 1) * side_t  # and the shift moves it


def test_bbox_obj_widens_the_tight_box():
    R, t, out = _scene(5)
    a = crop_record(out.rgb, K, R, t, KP, crop_size=32, seed=0)
    big = [0, 0, 640, 480]  # a (fake) whole-image bbox_obj: the crop must cover it
    b = crop_record(out.rgb, K, R, t, KP, crop_size=32, seed=0, bbox_obj=big)
    assert (b["box"][2] - b["box"][0]) > 2 * (a["box"][2] - a["box"][0])


def test_targets_are_normalised_gaussians_at_the_keypoints():
    R, t, out = _scene(6)
    c = crop_record(out.rgb, K, R, t, KP, crop_size=64, seed=0, sigma=1.5)
    tg, kp2d = c["target"], c["keypoints_2d"]
    assert tg.shape == (16, 64, 64) and tg.dtype == torch.float32
    assert torch.allclose(tg.sum((-1, -2)), torch.ones(16), atol=1e-5)
    peak = tg.flatten(1).argmax(1)
    assert torch.equal(torch.stack([peak % 64, peak // 64], 1), kp2d.round().long())
    # Against the formula exp(-d^2 / (2 sigma^2)) / sum, computed directly.
    g = torch.arange(64.0)
    d2 = (g[None, :, None] - kp2d[:, 1, None, None]) ** 2 + (g[None, None, :] - kp2d[:, 0, None, None]) ** 2
    ref = torch.exp(-d2 / (2 * 1.5**2))
    assert torch.allclose(tg, ref / ref.sum((-1, -2), keepdim=True), atol=1e-6)


@pytest.mark.parametrize("batch", BATCH_SHAPES)
def test_gaussian_heatmaps_batch_shapes(batch):
    pts = torch.full((*batch, 5, 2), 3.0)
    h = gaussian_heatmaps(pts, 8)
    assert h.shape == (*batch, 5, 8, 8) and h.dtype == torch.float32
    assert torch.allclose(h.sum((-1, -2)), torch.ones(*batch, 5))


def test_far_outside_keypoint_has_no_nan():
    h = gaussian_heatmaps(torch.tensor([[500.0, -300.0]]), 16)
    assert torch.isfinite(h).all() and h.sum() == pytest.approx(1.0)
    assert int(h[0].flatten().argmax()) == 15  # the nearest corner: row 0, column 15


@pytest.mark.parametrize("sigma", [1.0, 1.5, 3.0])
def test_target_entropy_is_the_continuous_one_for_wide_targets(sigma):
    # At a pixel pitch well below sigma the discretised Gaussian's entropy is log(2 pi e sigma^2).
    assert target_entropy(sigma, 16) == pytest.approx(16 * np.log(2 * np.pi * np.e * sigma**2), rel=1e-6)


@pytest.mark.parametrize("sigma", [0.15, 0.25, 0.5])
def test_target_entropy_is_the_mean_entropy_of_the_targets(sigma):
    # Monte Carlo over keypoints at uniform sub-pixel positions, away from the border.
    rng = np.random.default_rng(3)
    pts = torch.from_numpy(rng.uniform(12.0, 20.0, (4000, 2)))
    h = gaussian_heatmaps(pts, 32, sigma=sigma).double()  # (4000, 32, 32)
    entropies = -(h * torch.log(h.clamp_min(1e-300))).sum((-1, -2))
    stderr = float(entropies.std()) / np.sqrt(len(entropies))
    assert target_entropy(sigma) == pytest.approx(float(entropies.mean()), abs=4 * stderr + 1e-4)


def test_target_entropy_falls_to_zero_with_sigma():
    values = [target_entropy(s) for s in (0.02, 0.1, 0.25, 0.5, 1.0)]
    assert values[0] < 1e-3 and all(a < b for a, b in zip(values, values[1:]))
    assert target_entropy(0.2) > np.log(2 * np.pi * np.e * 0.2**2)  # where the continuous formula fails


@pytest.mark.parametrize(("bad", "name"), [({"sigma": -0.5}, "sigma"), ({"sigma": float("nan")}, "sigma"),
                                           ({"sigma": 1.0, "n_keypoints": 0}, "n_keypoints"),
                                           ({"sigma": 1.0, "samples": 0}, "samples")])
def test_target_entropy_rejects_bad_arguments(bad, name):
    with pytest.raises(ValueError, match=name):
        target_entropy(**bad)



# ----------------------------------------------------------------------------- one-hot targets (sigma = 0)


def _nearest_pixel_brute_force(pts: torch.Tensor, size: int) -> torch.Tensor:
    """``(M, 2)`` points -> ``(M, 2)`` ``(u, v)`` of the grid pixel at the least Euclidean distance."""
    g = torch.arange(size, dtype=torch.float64)
    grid = torch.stack(torch.meshgrid(g, g, indexing="xy"), -1).reshape(-1, 2)  # (r*r, 2) (u, v)
    d2 = ((pts.double()[:, None, :] - grid[None]) ** 2).sum(-1)  # (M, r*r)
    return grid[d2.argmin(1)].long()


def _argmax_uv(h: torch.Tensor) -> torch.Tensor:
    """``(M, r, r)`` heatmaps -> ``(M, 2)`` ``(u, v)`` of their largest pixel."""
    flat = h.flatten(-2).argmax(-1)
    return torch.stack([flat % h.shape[-1], flat // h.shape[-1]], -1)


def test_one_hot_puts_all_mass_on_the_nearest_pixel():
    rng = np.random.default_rng(0)
    # Inside, outside on each side, and far outside: the nearest pixel of the grid, clamped.
    pts = torch.from_numpy(rng.uniform(-20.0, 36.0, (2000, 2)))
    h = one_hot_heatmaps(pts, 16)
    assert h.shape == (2000, 16, 16)
    assert torch.equal(h.sum((-1, -2)), torch.ones(2000, dtype=h.dtype))
    assert set(h.unique().tolist()) == {0.0, 1.0}  # one pixel holds everything
    assert torch.equal(_argmax_uv(h), _nearest_pixel_brute_force(pts, 16))
    assert ((pts < -0.5) | (pts > 15.5)).any(-1).sum() > 500  # many points were outside the crop


def test_one_hot_round_trips_pixel_centres_and_edges():
    size = 8
    g = torch.arange(size, dtype=torch.float32)
    centres = torch.stack(torch.meshgrid(g, g, indexing="xy"), -1).reshape(-1, 2)  # (64, 2) every pixel
    assert torch.equal(_argmax_uv(one_hot_heatmaps(centres, size)), centres.long())  # centre -> its pixel
    jitter = torch.from_numpy(np.random.default_rng(1).uniform(-0.49, 0.49, centres.shape)).float()
    assert torch.equal(_argmax_uv(one_hot_heatmaps(centres + jitter, size)), centres.long())
    # Halves round up; the crop's outer edges (-0.5 and size - 0.5) stay on the border pixels.
    edges = torch.tensor([[2.5, 3.5], [-0.5, -0.5], [size - 0.5, size - 0.5], [-0.5, size - 0.5]])
    assert _argmax_uv(one_hot_heatmaps(edges, size)).tolist() == [[3, 4], [0, 0], [7, 7], [0, 7]]


def test_one_hot_is_the_limit_of_narrow_gaussians():
    rng = np.random.default_rng(2)
    pts = torch.from_numpy(rng.uniform(-5.0, 20.0, (500, 2)))
    frac = pts - pts.floor()
    pts = pts[((frac - 0.5).abs() > 0.05).all(-1)]  # away from ties, where the Gaussian splits its mass
    hard = gaussian_heatmaps(pts, 16, sigma=0)
    assert torch.equal(hard, one_hot_heatmaps(pts, 16).float()) and hard.dtype == torch.float32
    narrow = gaussian_heatmaps(pts, 16, sigma=0.05)
    assert (narrow - hard).abs().max() < 1e-6
    assert torch.equal(_argmax_uv(gaussian_heatmaps(pts, 16, sigma=0.3)), _argmax_uv(hard))


@pytest.mark.parametrize("batch", BATCH_SHAPES)
@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_one_hot_batch_shapes_and_dtype(batch, dtype):
    pts = torch.full((*batch, 5, 2), 3.2, dtype=dtype)
    h = one_hot_heatmaps(pts, 8)
    assert h.shape == (*batch, 5, 8, 8) and h.dtype == dtype
    assert torch.equal(h[..., 3, 3], torch.ones((*batch, 5), dtype=dtype))
    assert one_hot_heatmaps(torch.tensor([[1, 2]]), 4).dtype == torch.float32  # integer input
    assert gaussian_heatmaps(pts, 8, sigma=0).shape == (*batch, 5, 8, 8)


def test_one_hot_and_sigma_errors_name_the_argument():
    with pytest.raises(ValueError, match="points_2d"):
        one_hot_heatmaps(torch.zeros(4, 3), 8)
    with pytest.raises(ValueError, match="points_2d: must be finite"):
        one_hot_heatmaps(torch.tensor([[float("nan"), 1.0]]), 8)
    with pytest.raises(ValueError, match="size"):
        one_hot_heatmaps(torch.zeros(4, 2), 0)
    for sigma in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="sigma: must be a number of pixels >= 0"):
            gaussian_heatmaps(torch.zeros(4, 2), 8, sigma=sigma)
    with pytest.raises(ValueError, match="sigma: must be a positive number.*one_hot_heatmaps"):
        gaussian_log_heatmaps(torch.zeros(4, 2), 8, sigma=0)  # a one-hot has no finite log


def test_per_point_widths_give_each_point_its_own_gaussian():
    pts = torch.tensor([[[20.0, 30.0], [40.5, 12.0]], [[31.0, 31.0], [5.0, 60.0]]], dtype=torch.float64)
    sig = torch.tensor([[1.0, 2.5], [0.7, 4.0]], dtype=torch.float64)  # (S, N): one width per point
    h = gaussian_log_heatmaps(pts, 64, sig)
    for s in range(2):
        for n in range(2):
            assert torch.allclose(h[s, n], gaussian_log_heatmaps(pts[s, n], 64, float(sig[s, n])), atol=1e-12)
    # a width per keypoint, shared by every leading index (broadcasting)
    shared = gaussian_log_heatmaps(pts, 64, sig[0])
    assert torch.allclose(shared, gaussian_log_heatmaps(pts, 64, sig[:1].expand(2, 2)))
    bads = ((torch.tensor([[1.0, 0.0]]), "finite positive"), (torch.tensor([1.0, float("nan")]), "finite"),
            (torch.ones(3), "do not broadcast"), (torch.ones(2, 2, 2), "broadcast"),
            (torch.ones(2, 2, dtype=torch.long), "finite positive"))
    for bad, match in bads:
        with pytest.raises(ValueError, match=f"sigma: .*{match}"):
            gaussian_log_heatmaps(pts, 64, bad)


def test_target_entropy_of_one_hot_targets_is_zero():
    assert target_entropy(0, 16) == 0.0 and target_entropy(0.0) == 0.0
    h = gaussian_heatmaps(torch.from_numpy(np.random.default_rng(4).uniform(3, 12, (50, 2))), 16, sigma=0)
    assert float(-torch.special.xlogy(h, h).sum()) == 0.0  # the targets' own entropy (0 log 0 = 0)
    assert 0.0 < target_entropy(0.01) < target_entropy(0.05) < 0.05  # the Gaussians' entropy tends to it


def test_one_hot_targets_through_crop_record_and_the_dataset():
    R, t, out = _scene(6)
    c = crop_record(out.rgb, K, R, t, KP, crop_size=64, seed=0, sigma=0)
    tg, kp2d = c["target"], c["keypoints_2d"]
    assert tg.shape == (16, 64, 64) and tg.dtype == torch.float32
    assert torch.equal(tg.sum((-1, -2)), torch.ones(16))
    assert torch.equal(_argmax_uv(tg), _nearest_pixel_brute_force(kp2d, 64))
    soft = crop_record(out.rgb, K, R, t, KP, crop_size=64, seed=0, sigma=1.0)  # same draws, other targets
    assert torch.equal(soft["image"], c["image"]) and torch.equal(soft["keypoints_2d"], kp2d)
    recs = _records(2)
    ds = CropDataset(recs, {MUG.obj_id: KP}, crop_size=32, seed=0, sigma=0, augment=True)
    for i in range(2):
        item = ds[i]
        assert set(item["target"].unique().tolist()) == {0.0, 1.0}
        assert torch.equal(_argmax_uv(item["target"]), _nearest_pixel_brute_force(item["keypoints_2d"], 32))
    with pytest.raises(ValueError, match="sigma"):
        CropDataset(recs, {MUG.obj_id: KP}, sigma=-1.0)


def test_area_shrinking_matches_inter_area():
    img = np.random.default_rng(0).integers(0, 256, (256, 256, 3)).astype(np.uint8)
    A = crop_matrix(torch.tensor([-0.5, -0.5, 255.5, 255.5], dtype=torch.float64), 32).numpy()
    ours = _warp(img, A, 32, side=256.0).astype(float)
    ref = cv2.resize(img, (32, 32), interpolation=cv2.INTER_AREA).astype(float)
    assert np.abs(ours - ref).max() <= 1.0
    plain = cv2.warpAffine(img, A[:2], (32, 32), flags=cv2.INTER_LINEAR).astype(float)
    assert np.abs(plain - ref).mean() > 10 * max(np.abs(ours - ref).mean(), 0.1)  # bilinear alone aliases


def _records(n: int):
    recs = []
    for i in range(n):
        R, t, out = _scene(10 + i)
        recs.append(SimpleNamespace(rgb=out.rgb, K=K, R=R, t=t, obj_id=MUG.obj_id, bbox_obj=None))
    return recs


def test_dataset_is_deterministic_and_batches():
    recs = _records(3)
    ds = CropDataset(recs, {MUG.obj_id: KP}, crop_size=32, seed=7)
    a, b = ds[1], CropDataset(recs, {MUG.obj_id: KP}, crop_size=32, seed=7)[1]
    assert all(torch.equal(a[k], b[k]) for k in a if k != "obj_id") and a["obj_id"] == MUG.obj_id
    other = CropDataset(recs, {MUG.obj_id: KP}, crop_size=32, seed=8)[1]
    assert not torch.equal(a["box"], other["box"])
    batch = torch.utils.data.default_collate([ds[i] for i in range(3)])
    assert batch["image"].shape == (3, 3, 32, 32) and batch["target"].shape == (3, 16, 32, 32)
    assert batch["K"].shape == (3, 3, 3) and batch["t_est"].shape == (3, 3)
    assert batch["obj_id"].tolist() == [MUG.obj_id] * 3
    assert batch["image"].dtype == torch.float32 and 0 <= batch["image"].min() and batch["image"].max() <= 1


def test_augment_changes_images_per_epoch_and_keeps_keypoints_inside():
    recs = _records(2)
    plain = CropDataset(recs, {MUG.obj_id: KP}, crop_size=32, seed=0)
    aug = CropDataset(recs, {MUG.obj_id: KP}, crop_size=32, seed=0, augment=True)
    e0 = aug[0]
    assert not torch.equal(e0["image"], plain[0]["image"])
    aug.set_epoch(1)
    e1 = aug[0]
    assert not torch.equal(e0["image"], e1["image"])
    aug.set_epoch(0)
    assert torch.equal(aug[0]["image"], e0["image"])
    for i in range(2):
        for epoch in range(5):
            aug.set_epoch(epoch)
            k = aug[i]["keypoints_2d"]
            assert (k >= -0.5).all() and (k <= 31.5).all()


def test_cutout_paints_over_part_of_the_crop_and_keeps_everything_else():
    recs = _records(2)
    plain = CropDataset(recs, {MUG.obj_id: KP}, crop_size=32, seed=0, augment=True)
    zero = CropDataset(recs, {MUG.obj_id: KP}, crop_size=32, seed=0, augment=True, cutout=0.0)
    always = CropDataset(recs, {MUG.obj_id: KP}, crop_size=32, seed=0, augment=True, cutout=1.0)
    for i in range(2):
        a, b, c = plain[i], zero[i], always[i]
        # cutout 0 draws nothing more: the crops of earlier versions
        assert all(torch.equal(a[k], b[k]) for k in a if isinstance(a[k], torch.Tensor))
        assert torch.equal(a["target"], c["target"]) and torch.equal(a["K"], c["K"])  # only the image changes
        changed = (a["image"] != c["image"]).any(0).float().mean()
        assert 0.005 < float(changed) < 0.65  # 1-4 rectangles of 10-40 % of each side


def test_coarse_dropout_properties():
    img = np.full((40, 40, 3), 0.5, dtype=np.float32)
    out = coarse_dropout(img, np.random.default_rng(3), holes=(2, 2), size=(0.25, 0.25))
    assert out.dtype == np.float32 and (out >= 0).all() and (out <= 1).all()
    assert np.array_equal(img, np.full((40, 40, 3), 0.5, dtype=np.float32))  # the input is untouched
    assert 0 < (out != 0.5).any(-1).sum() <= 2 * 10 * 10  # two 10 x 10 holes at most
    assert np.array_equal(out, coarse_dropout(img, np.random.default_rng(3), holes=(2, 2), size=(0.25, 0.25)))
    with pytest.raises(ValueError, match="holes, size"):
        coarse_dropout(img, np.random.default_rng(0), holes=(0, 2))


def test_gaussian_targets_are_the_exponential_of_the_log_heatmaps():
    pts = torch.rand(16, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) * 70 - 3
    for sigma in (0.5, 1.0, 2.0):
        fast = gaussian_heatmaps(pts, 64, sigma)
        assert fast.dtype == torch.float32 and fast.shape == (16, 64, 64)
        ref = gaussian_log_heatmaps(pts, 64, sigma).exp().float()  # (N, r, r) exponentials, as before
        assert torch.allclose(fast, ref, rtol=1e-6, atol=1e-12)
        assert torch.allclose(fast.sum((-2, -1)), torch.ones(16), atol=1e-5)


def test_dataset_errors():
    recs = _records(1)
    with pytest.raises(ValueError, match="no keypoints for obj_ids"):
        CropDataset(recs, {1: KP})
    with pytest.raises(ValueError, match="same number"):
        CropDataset(recs, {MUG.obj_id: KP, 1: KP[:8]})
    with pytest.raises(TypeError, match="unexpected keywords"):
        CropDataset(recs, {MUG.obj_id: KP}, bogus=1)
    with pytest.raises(IndexError):
        CropDataset(recs, {MUG.obj_id: KP})[5]
    with pytest.raises(ValueError, match="rgb"):
        crop_record(np.zeros((10, 10)), K, np.eye(3), [0, 0, 1], KP)
    with pytest.raises(ValueError, match="behind the camera"):
        crop_record(np.zeros((10, 10, 3), np.uint8), K, np.eye(3), [0, 0, -1], KP)
    with pytest.raises(ValueError, match="tight"):
        crop_box([5, 5, 5, 9], np.random.default_rng(0))


def test_photometric_augmentations_stay_in_range_and_are_seeded():
    img = np.random.default_rng(0).random((16, 16, 3)).astype(np.float32)
    for fn in (random_gamma, gaussian_blur, gaussian_noise, iso_noise, colour_jitter, photometric):
        a = fn(img, np.random.default_rng(1))
        b = fn(img, np.random.default_rng(1))
        assert a.shape == img.shape and np.array_equal(a, b), fn.__name__
        assert not np.array_equal(a, img), fn.__name__
    out = photometric(img, np.random.default_rng(2))
    assert out.dtype == np.float32 and out.min() >= 0 and out.max() <= 1
    grey = np.full((8, 8, 3), 0.5, np.float32)
    assert np.allclose(random_gamma(grey, np.random.default_rng(0), 2.0, 2.0), 0.25)  # exact gamma
    with pytest.raises(ValueError, match="img"):
        photometric(np.zeros((4, 4)), np.random.default_rng(0))


def test_a_ground_truth_crop_is_centred_and_unscaled():
    """shift=False and scale_jitter=0: the crop box is the tight box, made square and 20 % larger,
    centred on it, whatever the generator draws."""
    tight = (10.0, 20.0, 50.0, 40.0)
    boxes = {tuple(crop_box(tight, np.random.default_rng(s), scale_jitter=0.0, shift=False))
             for s in range(5)}
    assert boxes == {(6.0, 6.0, 54.0, 54.0)}
    shifted = crop_box(tight, np.random.default_rng(0))
    assert not np.allclose(shifted, (6.0, 6.0, 54.0, 54.0))
    K = np.array([[500.0, 0, 159.5], [0, 500.0, 119.5], [0, 0, 1]])
    fields = dict(rgb=np.zeros((240, 320, 3), np.uint8), K=K, R=np.eye(3), t=np.array([0, 0, 0.5]), obj_id=1,
                  bbox_obj=[140, 100, 40, 40])
    rec = type("Rec", (), fields)()
    ds = CropDataset([rec, rec], {1: torch.tensor([[0.02, 0.0, 0.0], [-0.02, 0.01, 0.0]])}, crop_size=32,
                     position_noise=0.0, scale_jitter=0.0, shift=False, seed=3)
    assert torch.equal(ds[0]["K"], ds[1]["K"])  # nothing drawn: the same crop each time


def test_instances_with_keypoints_behind_the_camera_are_left_out_of_a_training_set():
    """A render can push an object against the lens; such an instance cannot be cropped, so the
    training set leaves it out and counts it (kipode.data.training_set.keypoints_in_front)."""
    from kipode.data.training_set import keypoints_in_front

    kp = {1: torch.tensor([[0.0, 0.0, 0.05], [0.0, 0.0, -0.05]], dtype=torch.float64)}
    eye = np.eye(3)
    far = SimpleNamespace(obj_id=1, R=eye, t=np.array([0.0, 0.0, 0.5]))
    touching = SimpleNamespace(obj_id=1, R=eye, t=np.array([0.0, 0.0, 0.03]))  # one keypoint at z = -0.02
    other = SimpleNamespace(obj_id=2, R=eye, t=np.array([0.0, 0.0, -1.0]))  # not the run's: the caller's
    kept, dropped = keypoints_in_front([far, touching, other], kp)
    assert kept == [far, other] and dropped == 1
    with pytest.raises(ValueError, match="behind the camera"):
        crop_record(np.zeros((48, 64, 3), np.uint8), np.diag([50.0, 50.0, 1.0]), eye, touching.t, kp[1])
