"""Tests of kipode.data.scenes (table-top scenes), kipode.data.photos and table-top datasets
(``write_dataset(layout="table")``)."""

from __future__ import annotations

import numpy as np
import pytest

from kipode.data.bop import BopDataset
from kipode.data.photos import PHOTO_NAMES, photo_background, photos
from kipode.data.scenes import TableCapture, look_at, sample_table_scene, upright_rotation
from kipode.data.synthetic import write_dataset
from kipode.objects import make_object

K_SMALL = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])


def test_look_at_is_an_opencv_camera_with_the_world_up_pointing_up_the_image():
    rng = np.random.default_rng(0)
    for _ in range(20):
        eye = rng.normal(size=3) + np.array([0, 0, 1.0])
        target = rng.normal(size=3) * 0.1
        cam_R_world, cam_t_world = look_at(eye, target)
        assert np.allclose(cam_R_world @ cam_R_world.T, np.eye(3), atol=1e-12)
        assert np.isclose(np.linalg.det(cam_R_world), 1.0)
        assert np.allclose(cam_R_world @ eye + cam_t_world, 0, atol=1e-12)  # the eye is the centre
        in_cam = cam_R_world @ target + cam_t_world
        assert np.allclose(in_cam[:2], 0, atol=1e-12) and in_cam[2] > 0  # the target on the optical axis
        up = cam_R_world @ np.array([0, 0, 1.0])
        assert up[1] < 0 and abs(up[0]) < 1e-12  # world up is image up (v decreases), no roll
    R_roll, _ = look_at(np.array([1.0, 0, 0]), np.zeros(3), roll=np.pi / 2)
    assert abs((R_roll @ np.array([0, 0, 1.0]))[1]) < 1e-12  # a quarter turn: up is now sideways


def test_look_at_straight_down_is_an_error():
    with pytest.raises(ValueError, match="straight up or down"):
        look_at(np.array([0, 0, 1.0]), np.zeros(3))


def test_upright_rotation_keeps_z_up_within_the_tilt_and_turns_freely():
    rng = np.random.default_rng(1)
    Rs = np.stack([upright_rotation(rng, tilt_deg=3.0) for _ in range(500)])
    assert np.allclose(Rs @ Rs.transpose(0, 2, 1), np.eye(3), atol=1e-12)
    tilt = np.degrees(np.arccos(np.clip(Rs[:, 2, 2], -1, 1)))
    assert np.percentile(tilt, 99) < 12 and 1.5 < tilt.mean() < 6  # |N(0, 3 deg)| has mean 2.4 deg
    yaw = np.arctan2(Rs[:, 1, 0], Rs[:, 0, 0])
    counts = np.histogram(yaw, bins=4, range=(-np.pi, np.pi))[0]
    assert counts.min() > 90  # any yaw: about 125 a quarter
    flat = np.stack([upright_rotation(rng, tilt_deg=0.0) for _ in range(5)])
    assert np.allclose(flat[:, 2], [0, 0, 1])


def test_table_scene_puts_objects_in_front_of_the_camera_reproducibly():
    meshes = [make_object(n).mesh for n in ("can", "box", "mug")]
    clutter = [make_object("bowl").mesh]
    capture = TableCapture(distance=(0.5, 1.0), elevation_deg=(20.0, 70.0))
    for seed in range(10):
        objects, others = sample_table_scene(np.random.default_rng(seed), meshes, clutter, capture)
        assert len(objects) == 3 and len(others) == 1
        for R, t in objects + others:
            assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(R), 1.0)
            assert t[2] > 0.1  # in front of the camera
        # The camera looks down at the table: world up (each object's z, tilted a few degrees at
        # most) points up the image and towards the camera.
        up = np.mean([R[:, 2] for R, _ in objects], axis=0)
        assert up[1] < 0 and up[2] < 0
    first = sample_table_scene(np.random.default_rng(3), meshes, clutter, capture)
    again = sample_table_scene(np.random.default_rng(3), meshes, clutter, capture)
    assert all(np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) for a, b in zip(first[0], again[0]))


def test_table_scene_without_tilt_puts_every_lowest_point_at_one_height():
    meshes = [make_object(n).mesh for n in ("can", "box", "mug", "bowl")]
    capture = TableCapture(tilt_deg=0.0, in_front=(1, 2))
    objects, _ = sample_table_scene(np.random.default_rng(5), meshes, [], capture)
    up = objects[0][0][:, 2]  # every object's z axis is the table's normal
    assert all(np.allclose(R[:, 2], up, atol=1e-12) for R, _ in objects)
    heights = [float(((np.asarray(m.vertices) @ R.T + t) @ up).min()) for (R, t), m in zip(objects, meshes)]
    assert np.ptp(heights) < 1e-9


def test_table_capture_checks_its_ranges():
    with pytest.raises(ValueError, match="distance"):
        TableCapture(distance=(1.0, 0.5))
    with pytest.raises(ValueError, match="elevation_deg"):
        TableCapture(elevation_deg=(10.0, 95.0))
    with pytest.raises(ValueError, match="in_front"):
        TableCapture(in_front=(2, 1))


def test_photos_are_real_rgb_images_and_backgrounds_are_reproducible():
    imgs = photos()
    assert len(imgs) == len(PHOTO_NAMES)
    assert all(im.ndim == 3 and im.shape[2] == 3 and im.dtype == np.uint8 and min(im.shape[:2]) >= 100
               for im in imgs)
    a = photo_background(np.random.default_rng(7), 96, 64)
    b = photo_background(np.random.default_rng(7), 96, 64)
    c = photo_background(np.random.default_rng(8), 96, 64)
    assert a.shape == (64, 96, 3) and np.array_equal(a, b) and not np.array_equal(a, c)
    assert a.std() > 5  # a photograph, not a flat colour


def test_write_dataset_table_layout(tmp_path):
    objs = [make_object(n) for n in ("can", "box", "mug")]
    kw = dict(n_images=4, seed=3, width=160, height=120, K=K_SMALL, objects_per_image=(2, 3),
              layout="table", capture=TableCapture(distance=(0.4, 0.6)), free_fraction=0.25,
              background="photo", distractors=(1, 1), progress=False)
    info = write_dataset(tmp_path / "a", objs, **kw)
    assert info["n_written"] == 4
    again = write_dataset(tmp_path / "b", objs, **kw)
    assert again["n_written"] == 4
    ra, rb = list(BopDataset(tmp_path / "a", split="train")), list(BopDataset(tmp_path / "b", split="train"))
    assert len(ra) == len(rb) > 0
    assert all(np.array_equal(x.R, y.R) and np.array_equal(x.rgb, y.rgb) for x, y in zip(ra, rb))
    settings = (tmp_path / "a" / "train" / "kipode_synthetic.json").read_text()
    assert '"layout": "table"' in settings and '"free_fraction": 0.25' in settings
    with pytest.raises(ValueError, match="other settings"):  # a resume with another capture is refused
        write_dataset(tmp_path / "a", objs, **{**kw, "capture": TableCapture(distance=(0.4, 0.7))})


def test_write_dataset_layout_errors(tmp_path):
    objs = [make_object("can")]
    with pytest.raises(ValueError, match="layout"):
        write_dataset(tmp_path, objs, n_images=1, layout="shelf", progress=False)
    with pytest.raises(ValueError, match="only for layout='table'"):
        write_dataset(tmp_path, objs, n_images=1, free_fraction=0.5, progress=False)
    with pytest.raises(ValueError, match="free_fraction"):
        write_dataset(tmp_path, objs, n_images=1, layout="table", free_fraction=1.5, progress=False)
    with pytest.raises(ValueError, match="background"):
        write_dataset(tmp_path, objs, n_images=1, background="poster", progress=False)
