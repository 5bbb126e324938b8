"""Tests of the BOP writer (kipode.data.synthetic) and reader (kipode.data.bop): round trips, resume,
the occlusion filter, file checks, and reading a hand-made dataset laid out like T-LESS."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
import trimesh

from kipode.data.bop import BopDataset
from kipode.data.synthetic import _make_image, bbox_of_mask, dataset_objects, write_dataset
from kipode.keypoints import farthest_point_sampling
from kipode.objects import make_object
from kipode.rendering import render

K_SMALL = np.array([[266.7, 0.0, 79.5], [0.0, 266.9, 59.5], [0.0, 0.0, 1.0]])  # YCB-V's camera, 160 x 120
SMALL = dict(width=160, height=120, K=K_SMALL, progress=False)
OBJS = [make_object("clamp"), make_object("can")]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("bop")
    info = write_dataset(root, OBJS, n_images=8, seed=5, occluders=(1, 2), write_depth=True,
                         images_per_scene=5, **SMALL)
    return root, info


def _scene(root, scene_id=0):
    return root / "train" / f"{scene_id:06d}"


def test_layout_and_summary(dataset):
    root, info = dataset
    assert info["n_images"] == 8 and info["n_written"] == 8 and info["bytes"] > 0
    assert info["images_per_second"] > 0
    for name in ("models/obj_000002.ply", "models/obj_000003.ply", "models/models_info.json", "camera.json",
                 "train/000000/scene_gt.json", "train/000000/scene_camera.json",
                 "train/000000/scene_gt_info.json", "train/000001/rgb/000002.jpg",
                 "train/000000/mask/000000_000000.png", "train/000000/mask_visib/000000_000000.png",
                 "train/000000/depth/000000.png"):
        assert (root / name).exists(), name
    gt = json.loads((_scene(root, 1) / "scene_gt.json").read_text())
    assert sorted(gt, key=int) == ["0", "1", "2"]  # 8 images in scenes of 5


def test_round_trip_poses_and_intrinsics(dataset):
    root, _ = dataset
    ds = BopDataset(root, split="train", max_occlusion=None)
    assert len(ds) == ds.n_instances
    seen = 0
    for scene_id in (0, 1):
        for im_id in range(5 if scene_id == 0 else 3):
            poses, _ = _make_image(scene_id * 5 + im_id, 5, OBJS, K_SMALL, 160, 120, (1, 3), (1, 2),
                                   (100.0, 250.0))
            recs = [r for r in ds if r.scene_id == scene_id and r.im_id == im_id]
            assert len(recs) == len(poses)
            for r, (j, R, t) in zip(recs, poses):
                assert r.obj_id == OBJS[j].obj_id
                assert np.allclose(r.R, R, atol=1e-12) and np.allclose(r.t, t, atol=1e-12)  # metres
                assert np.allclose(r.K, K_SMALL)
                seen += 1
    assert seen == len(ds)


def test_gt_info_agrees_with_the_masks(dataset):
    root, _ = dataset
    info = json.loads((_scene(root) / "scene_gt_info.json").read_text())
    for r in BopDataset(root, split="train", max_occlusion=None, scene_ids=[0]):
        entry = info[str(r.im_id)][r.gt_idx]
        full, visib = r.mask, r.mask_visib
        assert full.shape == (120, 160) and not (visib & ~full).any()
        assert entry["px_count_all"] == full.sum() and entry["px_count_visib"] == visib.sum()
        assert entry["visib_fract"] == pytest.approx(visib.sum() / max(full.sum(), 1))
        assert entry["bbox_visib"] == bbox_of_mask(visib)
        if full.any():  # bbox_obj is the whole projection's box: it holds the in-image silhouette
            x, y, w, h = entry["bbox_obj"]
            ys, xs = np.nonzero(full)
            assert x <= xs.min() and y <= ys.min() and xs.max() < x + w and ys.max() < y + h


def test_depth_and_keypoints_agree_with_the_poses(dataset):
    root, _ = dataset
    ds = BopDataset(root, split="train")
    kp = {o.obj_id: farthest_point_sampling(o.mesh, 16, seed=0).double().numpy() for o in OBJS}
    for r in list(ds)[:6]:
        depth = r.depth
        assert depth.dtype == np.float32 and depth.shape == (120, 160)
        P = kp[r.obj_id] @ r.R.T + r.t
        uvw = P @ r.K.T
        u, v = np.round(uvw[:, 0] / uvw[:, 2]).astype(int), np.round(uvw[:, 1] / uvw[:, 2]).astype(int)
        ok = (u >= 1) & (u < 159) & (v >= 1) & (v < 119)
        m = r.mask
        uu, vv = u[ok], v[ok]
        near = m[vv, uu] | m[vv - 1, uu] | m[vv + 1, uu] | m[vv, uu - 1] | m[vv, uu + 1]
        assert near.all()  # keypoint projections fall on the full mask
        # The stored depth (0.1 mm units) equals the pose's own render where the object is seen.
        own = render(ds.models[r.obj_id], r.R, r.t, r.K, 160, 120).depth
        vis = r.mask_visib & (own > 0)
        assert np.abs(depth[vis] - own[vis]).max() < 2e-4


def test_models_round_trip(dataset):
    root, _ = dataset
    ds = BopDataset(root, split="train")
    assert sorted(ds.models) == [2, 3] and ds.models_info[2]["diameter"] == pytest.approx(
        OBJS[0].models_info["diameter"])
    for o in OBJS:
        loaded = ds.models[o.obj_id]
        assert np.allclose(loaded.bounds, o.mesh.bounds, atol=1e-6)  # mm in the file, metres here
        R = np.array([[0.36, 0.48, -0.8], [-0.8, 0.6, 0.0], [0.48, 0.64, 0.6]])
        a = render(o.mesh, R, [0, 0, 0.5], K_SMALL, 160, 120)
        b = render(loaded, R, [0, 0, 0.5], K_SMALL, 160, 120)
        assert (a.mask != b.mask).sum() <= 0.01 * a.mask.sum()
        assert np.median(np.abs(a.rgb.astype(int) - b.rgb)[a.mask & b.mask]) <= 2


def test_textured_model_round_trip(tmp_path):
    box = make_object("box")
    write_dataset(tmp_path, [box], n_images=1, **SMALL)
    assert (tmp_path / "models" / "obj_000001.png").exists()
    loaded = BopDataset(tmp_path, split="train", max_occlusion=None).models[1]
    assert loaded.visual.kind == "texture"
    R = np.array([[0.36, 0.48, -0.8], [-0.8, 0.6, 0.0], [0.48, 0.64, 0.6]])
    a = render(box.mesh, R, [0, 0, 0.5], K_SMALL, 160, 120)
    b = render(loaded, R, [0, 0, 0.5], K_SMALL, 160, 120)
    assert np.median(np.abs(a.rgb.astype(int) - b.rgb)[a.mask & b.mask]) <= 2


def test_occlusion_filter_and_object_filter(dataset):
    root, _ = dataset
    all_recs = BopDataset(root, split="train", max_occlusion=None)
    kept = BopDataset(root, split="train")  # the paper's filter: visible and at most 95 % occluded
    want = [r for r in all_recs if r.px_count_visib > 0 and r.visib_fract >= 0.05 - 1e-12]
    assert [(r.scene_id, r.im_id, r.gt_idx) for r in kept] == [(r.scene_id, r.im_id, r.gt_idx) for r in want]
    strict = BopDataset(root, split="train", max_occlusion=0.5)
    assert all(r.visib_fract >= 0.5 for r in strict) and len(strict) <= len(kept)
    only = BopDataset(root, split="train", obj_ids=[3])
    assert {r.obj_id for r in only} == {3} and len(only) == sum(r.obj_id == 3 for r in kept)
    with pytest.raises(ValueError, match="available"):
        BopDataset(root, split="train", obj_ids=[9])
    with pytest.raises(ValueError, match="max_occlusion"):
        BopDataset(root, split="train", max_occlusion=1.5)


def test_resume_without_loss(tmp_path):
    full = tmp_path / "full"
    write_dataset(full, OBJS, n_images=6, seed=2, **SMALL)
    part = tmp_path / "part"
    write_dataset(part, OBJS, n_images=6, seed=2, **SMALL)
    # Simulate an interruption after image 3: later annotations gone, image 4's file written.
    scene = part / "train" / "000000"
    for name in ("scene_gt", "scene_camera", "scene_gt_info"):
        p = scene / f"{name}.json"
        d = json.loads(p.read_text())
        p.write_text(json.dumps({k: v for k, v in d.items() if int(k) < 4}))
    (scene / "rgb" / "000005.jpg").unlink()
    info = write_dataset(part, OBJS, n_images=6, seed=2, **SMALL)
    assert info["n_written"] == 2
    names = ("scene_gt.json", "scene_camera.json", "scene_gt_info.json", "rgb/000004.jpg", "rgb/000005.jpg")
    for name in names:
        assert (scene / name).read_bytes() == (full / "train" / "000000" / name).read_bytes(), name
    # Growing the dataset adds images; changing its settings is refused.
    assert write_dataset(part, OBJS, n_images=7, seed=2, **SMALL)["n_written"] == 1
    with pytest.raises(ValueError, match="other settings"):
        write_dataset(part, OBJS, n_images=7, seed=3, **SMALL)


def test_parallel_writer_writes_the_same_files(tmp_path, monkeypatch):
    """workers=2 renders in two processes; every file (two scenes' worth, a resume included) is
    byte-identical to the single-process dataset's."""
    import kipode.data.synthetic as synthetic

    monkeypatch.setattr(synthetic, "POOL_MIN_IMAGES", 4)  # the pool even for these few images
    one, two = tmp_path / "one", tmp_path / "two"
    write_dataset(one, OBJS, n_images=10, seed=4, images_per_scene=4, write_depth=True, **SMALL)
    # two scenes of four images: on the pool; then the resume's last two images, in this process
    write_dataset(two, OBJS, n_images=8, seed=4, images_per_scene=4, write_depth=True, workers=2, **SMALL)
    info = write_dataset(two, OBJS, n_images=10, seed=4, images_per_scene=4, write_depth=True, workers=2,
                         **SMALL)
    assert info["n_written"] == 2
    files = sorted(p.relative_to(one) for p in one.rglob("*") if p.is_file())
    assert len(files) > 30 and files == sorted(p.relative_to(two) for p in two.rglob("*") if p.is_file())
    for name in files:
        assert (one / name).read_bytes() == (two / name).read_bytes(), name


def test_writer_argument_errors(tmp_path):
    with pytest.raises(ValueError, match="image_format"):
        write_dataset(tmp_path, OBJS, n_images=1, image_format="bmp", **SMALL)
    with pytest.raises(ValueError, match="workers: must be a positive int"):
        write_dataset(tmp_path, OBJS, n_images=1, workers=0, **SMALL)
    with pytest.raises(ValueError, match="objects_per_image"):
        write_dataset(tmp_path, OBJS, n_images=1, objects_per_image=(0, 2), **SMALL)
    with pytest.raises(ValueError, match="obj_ids"):
        write_dataset(tmp_path, [OBJS[0], OBJS[0]], n_images=1, **SMALL)


def test_both_writers_render_kipodes_five_objects_by_default_and_refuse_none_or_a_repeated_id(tmp_path):
    from kipode.data.multiview_data import write_multiview_dataset
    from kipode.objects import OBJECT_NAMES

    assert [o.name for o in dataset_objects(None)] == list(OBJECT_NAMES)
    for write in (lambda objs: write_dataset(tmp_path / "a", objs, n_images=1, **SMALL),
                  lambda objs: write_multiview_dataset(tmp_path / "b", objs, scenes=1, views=2)):
        with pytest.raises(ValueError, match="need at least one object"):
            write([])
        with pytest.raises(ValueError, match="obj_ids must be distinct"):
            write([OBJS[0], OBJS[0]])


@pytest.fixture
def copy(dataset, tmp_path):
    root, _ = dataset
    dst = tmp_path / "copy"
    shutil.copytree(root, dst)
    return dst


def _edit(path, fn):
    d = json.loads(path.read_text())
    fn(d)
    path.write_text(json.dumps(d))


def test_truncated_json_names_the_file(copy):
    p = _scene(copy) / "scene_gt.json"
    p.write_text(p.read_text()[:-40])
    with pytest.raises(ValueError, match=r"scene_gt\.json: truncated JSON"):
        BopDataset(copy, split="train")


def test_missing_image_names_the_folder(copy):
    (_scene(copy) / "rgb" / "000000.jpg").unlink()
    with pytest.raises(FileNotFoundError, match="im_id 0"):
        BopDataset(copy, split="train", max_occlusion=None)


def test_unknown_obj_id(copy):
    _edit(_scene(copy) / "scene_gt.json", lambda d: d["0"][0].update(obj_id=42))
    with pytest.raises(ValueError, match="unknown obj_id 42"):
        BopDataset(copy, split="train")


def test_metres_instead_of_millimetres(copy):
    _edit(_scene(copy) / "scene_gt.json", lambda d: d["0"][0].update(cam_t_m2c=[0.01, 0.02, 0.5]))
    with pytest.raises(ValueError, match="look like metres"):
        BopDataset(copy, split="train")


def test_not_a_rotation(copy):
    _edit(_scene(copy) / "scene_gt.json", lambda d: d["0"][0].update(cam_R_m2c=[2, 0, 0, 0, 1, 0, 0, 0, 1]))
    with pytest.raises(ValueError, match="scene_gt.json image 0 entry 0: 'cam_R_m2c' is not a rotation"):
        BopDataset(copy, split="train")
    reflection = [-1, 0, 0, 0, 1, 0, 0, 0, 1]  # orthonormal, but det = -1
    _edit(_scene(copy) / "scene_gt.json", lambda d: d["0"][0].update(cam_R_m2c=reflection))
    with pytest.raises(ValueError, match="det = -1"):
        BopDataset(copy, split="train")


def test_rounded_rotations_are_projected_onto_so3(copy):
    """Real annotations are rounded (LM-O: |R R^T - I| about 1e-2, det 1.014): the reader accepts
    them and returns the nearest rotation, orthonormal to float precision."""
    gen = np.random.default_rng(0)
    before = {}

    def perturb(d):
        for k, entries in d.items():
            for e in entries:
                R = np.asarray(e["cam_R_m2c"], dtype=np.float64).reshape(3, 3)
                before[(int(k), len(before))] = R
                e["cam_R_m2c"] = [float(x) for x in ((R * 1.005 + gen.uniform(-4e-3, 4e-3, (3, 3))).round(4)
                                                     .reshape(-1))]

    _edit(_scene(copy) / "scene_gt.json", perturb)
    recs = list(BopDataset(copy, split="train", max_occlusion=None, scene_ids=[0]))
    assert len(recs) == len(before) > 0
    for r in recs:
        assert np.abs(r.R @ r.R.T - np.eye(3)).max() < 1e-6 and abs(np.linalg.det(r.R) - 1) < 1e-6
    rounded = list(BopDataset(copy, split="train", max_occlusion=None, scene_ids=[0]))
    originals = list(before.values())
    for r, R0 in zip(rounded, originals):
        assert np.abs(r.R - R0).max() < 1e-2  # the nearest rotation is the one that was rounded


def test_wrong_shapes_and_missing_keys(copy):
    _edit(_scene(copy) / "scene_camera.json", lambda d: d["1"].update(cam_K=[1, 2, 3]))
    with pytest.raises(ValueError, match="cam_K.*9 numbers"):
        BopDataset(copy, split="train")
    _edit(_scene(copy) / "scene_camera.json", lambda d: d.pop("1"))
    with pytest.raises(ValueError, match="scene_camera.json: no entry for image 1"):
        BopDataset(copy, split="train")


def test_missing_split_lists_what_is_there(copy):
    with pytest.raises(FileNotFoundError, match="train"):
        BopDataset(copy, split="test")


def test_reads_a_tless_like_layout(tmp_path):
    """A hand-made dataset: models_cad/, png rgb (grey-scale), no masks or depth, integer mm poses."""
    root = tmp_path / "tless"
    scene = root / "test_primesense" / "000001"
    (scene / "rgb").mkdir(parents=True)
    (root / "models_cad").mkdir()
    (root / "models_cad" / "models_info.json").write_text(json.dumps(
        {"1": {"diameter": 63.5, "min_x": -17.5, "min_y": -17.5, "min_z": -30.0, "size_x": 35.0,
               "size_y": 35.0, "size_z": 60.0,
               "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}}))
    K = [1075.65, 0.0, 360.0, 0.0, 1073.90, 270.0, 0.0, 0.0, 1.0]
    (scene / "scene_camera.json").write_text(json.dumps({"3": {"cam_K": K, "depth_scale": 0.1, "elev": 45}}))
    R = [1, 0, 0, 0, -1, 0, 0, 0, -1]
    (scene / "scene_gt.json").write_text(json.dumps(
        {"3": [{"cam_R_m2c": R, "cam_t_m2c": [10, -20, 650], "obj_id": 1},
               {"cam_R_m2c": R, "cam_t_m2c": [100, 20, 700], "obj_id": 1}]}))
    info = {"bbox_obj": [300, 200, 60, 90], "bbox_visib": [300, 200, 60, 90], "px_count_all": 4000,
            "px_count_valid": 3900, "px_count_visib": 3000, "visib_fract": 0.75}
    hidden = dict(info, px_count_visib=40, visib_fract=0.01, bbox_visib=[310, 210, 5, 8])
    (scene / "scene_gt_info.json").write_text(json.dumps({"3": [info, hidden]}))
    cv2.imwrite(str(scene / "rgb" / "000003.png"), np.full((540, 720), 90, np.uint8))
    ds = BopDataset(root, split="test_primesense")
    assert len(ds) == 1 and ds.n_instances == 2  # the 99 % occluded instance is filtered out
    r = ds[0]
    assert (r.scene_id, r.im_id, r.gt_idx, r.obj_id) == (1, 3, 0, 1)
    assert np.allclose(r.t, [0.010, -0.020, 0.650]) and np.allclose(r.R, np.diag([1.0, -1.0, -1.0]))
    assert np.allclose(r.K.reshape(-1), K)
    assert r.rgb.shape == (540, 720, 3) and (r.rgb == 90).all()
    assert r.depth is None and r.mask is None and r.mask_visib is None
    assert list(r.bbox_obj) == [300, 200, 60, 90] and r.visib_fract == 0.75
    assert ds.models_info[1]["diameter"] == 63.5
    assert ds.models.path(1).name == "obj_000001.ply"


def test_write_ply_keeps_vertex_and_face_colours(tmp_path):
    from kipode.data.bop_io import write_ply
    from kipode.objects import load_mesh

    mesh = trimesh.creation.box(extents=(0.02, 0.03, 0.04))
    rng = np.random.default_rng(0)
    colours = rng.integers(0, 256, (8, 4), dtype=np.uint8)
    mesh.visual = trimesh.visual.ColorVisuals(mesh=mesh, vertex_colors=colours)
    write_ply(tmp_path / "v.ply", mesh)
    back = load_mesh(tmp_path / "v.ply", units="mm")
    assert np.allclose(back.vertices, mesh.vertices, atol=1e-6)
    assert (np.asarray(back.visual.vertex_colors)[:, :3] == colours[:, :3]).all()
    # Face colours: each vertex gets one copy per colour of its faces, so every face keeps its colour.
    clamp = make_object("clamp").mesh
    write_ply(tmp_path / "f.ply", clamp)
    back = load_mesh(tmp_path / "f.ply", units="mm")
    vc = np.asarray(back.visual.vertex_colors)[:, :3][np.asarray(back.faces)]  # (F, 3, 3)
    assert (vc == vc[:, :1]).all()  # one colour per face
    want = np.asarray(clamp.visual.face_colors)[:, :3]
    assert (vc[:, 0] == want).all() and np.allclose(back.triangles, clamp.triangles, atol=1e-6)


def test_render_cli_writes_a_readable_dataset_and_resumes(tmp_path, capsys):
    from kipode.cli import main

    args = ["render", "--out", str(tmp_path / "ds"), "--split", "test", "--seed", "4", "--objects", "box",
            "clamp", "--objects-per-image", "1", "2", "--no-progress"]
    assert main(args + ["--images", "2"]) == 0
    assert "2 images (2 new)" in capsys.readouterr().out
    records = list(BopDataset(tmp_path / "ds", split="test"))
    assert 2 <= len(records) <= 4 and {int(r.obj_id) for r in records} <= {1, 2}
    assert records[0].rgb.shape == (480, 640, 3)
    assert main(args + ["--images", "3"]) == 0  # resumes: only the third image is new
    assert "3 images (1 new)" in capsys.readouterr().out
    assert main(args[:-3] + ["3", "3", "--images", "1"]) == 2
    assert "objects-per-image: MAX 3 exceeds the 2 objects" in capsys.readouterr().err


def test_new_render_options_leave_earlier_datasets_unchanged(tmp_path):
    """distance, background and distractors only enter the settings (and the draws) when used, so a
    dataset written before them still resumes; when used, they do what they say."""
    import kipode.data.synthetic as synthetic

    base = synthetic._settings(OBJS, "train", 5, 160, 120, K_SMALL, (1, 3), (1, 2), (100.0, 250.0), "jpg",
                               1000, False)
    assert "distance" not in base and "background" not in base and "distractors" not in base
    poses, out = _make_image(0, 5, OBJS, K_SMALL, 160, 120, (1, 3), (1, 2), (100.0, 250.0))
    again, out2 = _make_image(0, 5, OBJS, K_SMALL, 160, 120, (1, 3), (1, 2), (100.0, 250.0), None, "simple",
                              (0, 0))
    assert np.array_equal(out.rgb, out2.rgb)
    far = [t[2] for g in range(6) for _, _, t in
           _make_image(g, 5, OBJS, K_SMALL, 160, 120, (1, 3), (0, 0), (100.0, 250.0), (0.9, 1.1))[0]]
    assert all(0.9 <= z <= 1.1 for z in far)
    args = (1, 5, OBJS, K_SMALL, 160, 120, (1, 2), (0, 0), (100.0, 250.0), None, "clutter")
    plain_poses, _ = _make_image(*args, (0, 0))
    busy_poses, busy = _make_image(*args, (2, 2))
    # the annotated poses are drawn first, so distractors leave them alone; two more meshes are rendered
    assert [(j, R.tolist(), t.tolist()) for j, R, t in busy_poses] == \
        [(j, R.tolist(), t.tolist()) for j, R, t in plain_poses]
    assert len(busy.masks) == len(busy_poses) + 2
    with pytest.raises(ValueError, match="background"):
        write_dataset(tmp_path, OBJS, n_images=1, background="poster", **SMALL)
    with pytest.raises(ValueError, match="distance"):
        write_dataset(tmp_path, OBJS, n_images=1, distance=(1.0, 0.5), **SMALL)


def test_render_models_writes_a_dataset_of_those_objects(tmp_path, capsys):
    """`render --models DIR` renders anyone's BOP objects; the dataset then brings them back by name."""
    from kipode.cli import main
    from kipode.data.bop import dataset_objects
    from kipode.data.synthetic import write_models

    models = write_models(tmp_path / "theirs", [make_object("clamp"), make_object("mug")])
    camera = tmp_path / "camera.json"
    intrinsics = {"fx": 266.7, "fy": 266.9, "cx": 79.5, "cy": 59.5, "width": 160, "height": 120}
    camera.write_text(json.dumps(intrinsics))
    out = tmp_path / "synth"
    rc = main(["render", "--models", str(models), "--objects", "clamp", "5", "--camera", str(camera),
               "--distance", "400", "600", "--background", "clutter", "--distractors", "0", "1",
               "--out", str(out), "--images", "3", "--objects-per-image", "1", "2", "--no-progress",
               "--workers", "1"])
    assert rc == 0 and "3 images" in capsys.readouterr().out
    ds = BopDataset(out, split="train", max_occlusion=None)
    assert set(ds.obj_ids) <= {2, 5} and all(0.39 < r.t[2] < 0.61 for r in ds)
    assert ds[0].rgb.shape == (120, 160, 3)
    assert [(o.obj_id, o.name) for o in dataset_objects(out)] == [(2, "clamp"), (5, "mug")]
    assert main(["render", "--models", str(models), "--objects", "teapot", "--out", str(out)]) == 2
    assert "unknown ['teapot']" in capsys.readouterr().err
