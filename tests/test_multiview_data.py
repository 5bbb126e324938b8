"""Tests of kipode.data.multiview_data and kipode.multiview_eval: multi-view BOP sets, their cameras, and
``evaluate --views K``."""

from __future__ import annotations

import hashlib
import json
import math
import re

import numpy as np
import pytest
import torch

from kipode.approximations import Tau
from kipode.data.bop import BopDataset, lmo_root
from kipode.data.bop_io import parse_camera_pose, read_json, write_json_atomic
from kipode.data.multiview_data import (
    MULTIVIEW_CAPTURE,
    cameras_from_objects,
    group_records,
    sample_multiview_scene,
    scene_cameras,
    synthetic_multiview_test_set,
    write_multiview_dataset,
)
from kipode.data.synthetic import write_dataset
from kipode.evaluate import evaluate_cases
from kipode.keypoints import default_keypoints
from kipode.multiview_eval import (
    ViewGroup,
    evaluate_views,
    fit_fused_tau,
    fused_distribution_for,
    make_view_groups,
)
from kipode.objects import make_object
from tests.helpers import one_thread  # noqa: F401  (autouse fixture: one intra-op thread)

K_SMALL = [[266.7, 0, 79.5], [0, 266.9, 59.5], [0, 0, 1]]
TINY = dict(width=160, height=120, K=K_SMALL, distractors=(0, 0), progress=False)
SEED = 5
FAST = dict(recursion=2, translation_steps=3, progress=False)  # 4608 x 9 poses per view


def _objects():
    return [make_object("box"), make_object("clamp")]


@pytest.fixture(scope="module")
def mv_root(tmp_path_factory):
    """Two scenes of the box and the clamp, each seen by two cameras, 160 x 120."""
    root = tmp_path_factory.mktemp("mv") / "bop"
    write_multiview_dataset(root, _objects(), scenes=2, views=2, seed=SEED, objects_per_scene=(2, 2), **TINY)
    return root


@pytest.fixture(scope="module")
def groups(mv_root):
    ds = BopDataset(mv_root, split="test")
    return make_view_groups(ds, default_keypoints(), views=2, oracle_sigma=1.5, seed=1, progress=False)


@pytest.fixture(scope="module")
def broad_groups(mv_root):
    """The oracle's heatmaps at 4 px: posteriors wider than recursion 2's cells (7 degrees), also fused."""
    ds = BopDataset(mv_root, split="test")
    return make_view_groups(ds, default_keypoints(), views=2, oracle_sigma=4.0, seed=1, progress=False)


def _tree_hash(path) -> str:
    h = hashlib.sha256()
    for p in sorted(path.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(path)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


# ------------------------------------------------------------------------------------- the files


def test_each_pose_in_a_camera_is_the_camera_times_the_world_pose(mv_root):
    ds = BopDataset(mv_root, split="test", max_occlusion=None)
    assert len(ds) == 2 * 2 * 2  # scenes x views x objects
    for r in ds.records:
        cam = read_json(r.scene_dir / "scene_camera.json")[str(r.im_id)]
        assert len(cam["cam_R_w2c"]) == 9 and len(cam["cam_t_w2c"]) == 3 and len(cam["cam_K"]) == 9
        world = read_json(r.scene_dir / "scene_world.json")["objects"][r.gt_idx]
        assert world["obj_id"] == r.obj_id
        world_R_obj = np.asarray(world["world_R_obj"]).reshape(3, 3)
        world_t_obj = np.asarray(world["world_t_obj"]) / 1000.0
        # cam_T_obj = cam_T_world @ world_T_obj, to the rounding of the files (floats in full, mm)
        np.testing.assert_allclose(r.R, r.cam_R_w2c @ world_R_obj, atol=1e-9)
        np.testing.assert_allclose(r.t, r.cam_R_w2c @ world_t_obj + r.cam_t_w2c, atol=1e-9)
        # the camera's pose as the reader exposes it is the file's, in metres
        np.testing.assert_allclose(r.cam_t_w2c, np.asarray(cam["cam_t_w2c"]) / 1000.0, atol=1e-12)


def test_the_files_are_the_scene_drawn_from_the_seed(mv_root):
    objects = _objects()
    for s in range(2):
        scene = sample_multiview_scene(np.random.default_rng([SEED, s]), objects, 2, MULTIVIEW_CAPTURE,
                                       objects_per_scene=(2, 2), distractors=(0, 0))
        cams = read_json(mv_root / "test" / f"{s:06d}" / "scene_camera.json")
        gts = read_json(mv_root / "test" / f"{s:06d}" / "scene_gt.json")
        for k in range(2):
            np.testing.assert_allclose(np.reshape(cams[str(k)]["cam_R_w2c"], (3, 3)), scene.cam_R_world[k])
            for gt, (j, R, t) in zip(gts[str(k)], scene.poses_in_camera(k)):
                assert gt["obj_id"] == objects[j].obj_id
                np.testing.assert_allclose(np.reshape(gt["cam_R_m2c"], (3, 3)), R)
                np.testing.assert_allclose(np.asarray(gt["cam_t_m2c"]) / 1000.0, t)


def test_the_cameras_stand_around_the_scene_and_look_at_it(mv_root):
    ds = BopDataset(mv_root, split="test", max_occlusion=None)
    cams = scene_cameras(ds)
    for s in range(2):
        centres = [-(R.T @ t) for R, t in (cams[(s, 0)], cams[(s, 1)])]  # camera centres in the world
        for c in centres:
            assert c[2] > 0  # above the table
            dist = float(np.linalg.norm(c))
            assert 0.4 < dist < 1.5  # MULTIVIEW_CAPTURE's 0.6 to 1.2 m from an aim point near the origin
        az = [math.atan2(c[1], c[0]) for c in centres]
        gap = abs((math.degrees(az[1] - az[0]) + 180.0) % 360.0 - 180.0)
        assert gap > 100.0  # two cameras: 180 degrees apart, +- a quarter of the spacing
    for r in ds.records:  # every object is seen in front of every camera
        assert r.t[2] > 0.3


def test_a_resumed_write_adds_only_what_is_missing_and_settings_must_match(tmp_path):
    root = tmp_path / "bop"
    objs = [make_object("box")]
    write_multiview_dataset(root, objs, scenes=1, views=2, seed=2, **TINY)
    before = _tree_hash(root / "test")
    (root / "test" / "000000" / "rgb" / "000001.jpg").unlink()
    info = write_multiview_dataset(root, objs, scenes=1, views=2, seed=2, **TINY)
    assert info["n_written"] == 1 and _tree_hash(root / "test") == before  # the same bytes again
    assert write_multiview_dataset(root, objs, scenes=1, views=2, seed=2, **TINY)["n_written"] == 0
    with pytest.raises(ValueError, match="kipode_multiview.json.*differing: \\['seed'\\]"):
        write_multiview_dataset(root, objs, scenes=1, views=2, seed=3, **TINY)


@pytest.mark.parametrize("kwargs, match", [(dict(views=0), "views: must be a positive int"),
                                           (dict(scenes=0), "scenes: must be a positive int"),
                                           (dict(objects_per_scene=(0, 1)), "objects_per_scene"),
                                           (dict(background="marble"), "background: must be one of")])
def test_bad_writer_arguments_name_the_argument(tmp_path, kwargs, match):
    args = dict(scenes=1, views=2, **TINY) | kwargs
    with pytest.raises(ValueError, match=match):
        write_multiview_dataset(tmp_path / "x", [make_object("box")], **args)


# ------------------------------------------------------------------------------------- the reader and cameras


def test_datasets_without_camera_poses_read_as_before(tmp_path):
    root = tmp_path / "single"
    write_dataset(root, [make_object("box")], split="test", n_images=1, progress=False, width=160, height=120,
                  K=K_SMALL, size_px=(50.0, 70.0))
    ds = BopDataset(root, split="test")
    assert all(r.cam_R_w2c is None and r.cam_t_w2c is None for r in ds.records)
    with pytest.raises(ValueError, match=r"scene_camera.json: image 0 has no camera pose.*source='objects'"):
        scene_cameras(ds)
    with pytest.raises(ValueError, match="source: must be one of"):
        scene_cameras(ds, "robot")
    # one key without the other names the file's entry and the missing key
    path = root / "test" / "000000" / "scene_camera.json"
    cams = read_json(path)
    cams["0"]["cam_R_w2c"] = [1, 0, 0, 0, 1, 0, 0, 0, 1]
    write_json_atomic(path, cams)
    with pytest.raises(ValueError, match="scene_camera.json image 0: has cam_R_w2c but no 'cam_t_w2c'"):
        BopDataset(root, split="test")


def test_parse_camera_pose_checks_the_rotation_and_converts_mm():
    assert parse_camera_pose({"cam_K": [1] * 9}, "here") is None
    R, t = parse_camera_pose({"cam_R_w2c": [0, -1, 0, 1, 0, 0, 0, 0, 1], "cam_t_w2c": [10, 20, 1000]}, "here")
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(t, [0.01, 0.02, 1.0])
    with pytest.raises(ValueError, match="here: 'cam_R_w2c' is not a rotation"):
        parse_camera_pose({"cam_R_w2c": [1, 0, 0, 0, 1, 0, 0, 0, -1], "cam_t_w2c": [0, 0, 0]}, "here")


def test_the_cameras_from_the_objects_are_the_recorded_ones_relative_to_the_first(mv_root):
    ds = BopDataset(mv_root, split="test", max_occlusion=None)
    recorded, derived = scene_cameras(ds), scene_cameras(ds, "objects")
    assert set(recorded) == set(derived)
    for (s, im), (R, t) in derived.items():
        R0, t0 = recorded[(s, 0)]
        Rk, tk = recorded[(s, im)]
        np.testing.assert_allclose(R, Rk @ R0.T, atol=1e-9)  # cam_k_T_world @ inv(cam_0_T_world)
        np.testing.assert_allclose(t, tk - Rk @ R0.T @ t0, atol=1e-9)
    assert np.array_equal(derived[(0, 0)][0], np.eye(3)) and not derived[(0, 0)][1].any()


def test_one_disagreeing_object_does_not_move_the_consensus_camera():
    from types import SimpleNamespace as NS

    from kipode.so3 import random_rotations

    g = torch.Generator().manual_seed(0)
    Rs = random_rotations(5, generator=g, dtype=torch.float64).numpy()
    cam_R, cam_t = Rs[4], np.array([0.1, -0.05, 0.2])  # camera 1 in camera 0's frame
    records = []
    for oid in (1, 2, 3):
        t = np.array([0.05 * oid, 0.0, 0.8])
        records.append(NS(scene_id=0, im_id=0, gt_idx=oid - 1, obj_id=oid, R=Rs[oid], t=t))
        R1, t1 = cam_R @ Rs[oid], cam_R @ t + cam_t
        if oid == 3:  # moved (or mis-annotated) between the frames
            R1 = Rs[0] @ R1
        records.append(NS(scene_id=0, im_id=1, gt_idx=oid - 1, obj_id=oid, R=R1, t=t1))
    cams = cameras_from_objects(records)
    np.testing.assert_allclose(cams[(0, 1)][0], cam_R, atol=1e-12)
    np.testing.assert_allclose(cams[(0, 1)][1], cam_t, atol=1e-12)
    # the groups keep the objects that stood still in both views, and drop the moved one's disagreeing view
    kept = group_records(records, 2, cameras=cams)
    assert [[records[i].obj_id for i in g] for g in kept] == [[1, 1], [2, 2]]
    assert [len(g) for g in group_records(records, 1, cameras=cams)] == [2, 2, 1]


@pytest.mark.skipif(lmo_root() is None, reason="no LM-O at hand")
def test_lmo_cameras_from_a_consensus_keep_every_kept_view_consistent():
    ds = BopDataset(lmo_root(), split="test")
    cams = scene_cameras(ds, "objects")
    kept = group_records(ds.records, 2, cameras=cams)
    assert len(kept) == len(ds.obj_ids)  # every object of the static scene has views that agree
    n_views = 0
    for g in kept:
        ref = ds.records[g[0]]
        R0, t0 = cams[(ref.scene_id, ref.im_id)]
        world_R, world_t = R0.T @ ref.R, R0.T @ (ref.t - t0)
        for i in g:
            r = ds.records[i]
            Rk, tk = cams[(r.scene_id, r.im_id)]
            angle = math.degrees(math.acos(np.clip((np.trace((Rk @ world_R).T @ r.R) - 1) / 2, -1, 1)))
            assert angle <= 2.0 and np.linalg.norm(Rk @ world_t + tk - r.t) <= 0.02
        n_views += len(g)
    assert n_views >= 0.6 * len(ds)  # most of the 310 kept instances agree with the consensus cameras


# ------------------------------------------------------------------------------------- evaluation


def test_one_view_is_the_single_view_protocol_on_the_same_crops(mv_root, groups):
    from kipode.cases import make_cases
    from kipode.data.crops import CropDataset

    assert len(groups) == 4 and all(isinstance(g, ViewGroup) and g.n_views == 2 for g in groups)
    assert [g.name for g in groups] == ["box", "box", "clamp", "clamp"]
    # a view's crop is the one the single-view command cuts for that record (crop i from (seed, i))
    ds = BopDataset(mv_root, split="test")
    crops = CropDataset(list(ds), default_keypoints(), crop_size=64, seed=1, position_noise=0.010)
    cases = make_cases(crops, default_keypoints(), oracle_sigma=1.5, progress=False)
    first = {(int(ds.records[i].scene_id), int(ds.records[i].im_id), int(ds.records[i].obj_id)): c
             for i, c in zip(sorted(range(len(ds)), key=lambda i: ds.records[i].obj_id), cases)}
    for g in groups:
        c = first[(g.scene_id, g.im_ids[0], g.obj_id)]
        assert torch.equal(c.log_heatmaps, g.cases[0].log_heatmaps) and torch.equal(c.t_est, g.cases[0].t_est)
    one = evaluate_views(groups, 1, seed=3, **FAST)
    single = evaluate_cases([g.cases[0] for g in groups], seed=3, **FAST)
    assert set(one.results) == {1}
    assert abs(one.results[1].mean_ll - single.mean_ll) <= 1e-6
    for name, o in single.objects.items():
        np.testing.assert_allclose(one.results[1].objects[name].log_likelihoods, o.log_likelihoods, atol=1e-6)
        assert one.results[1].objects[name].credible_masses == pytest.approx(o.credible_masses, abs=1e-6)


def test_a_second_oracle_view_raises_the_fused_mean_ll_and_narrows_the_spread(broad_groups):
    # A second calibrated view of the same instance adds evidence: the fused meanLL rises where the grid
    # resolves the fused posterior (read at the truth's nearest cell, a posterior narrower than the
    # cells loses what it gained: the discretisation floor; at 1.5 px on recursion 2 it does lose)
    groups = broad_groups
    ev = evaluate_views(groups, 2, seed=0, **FAST)
    by = ev.mean_ll_by_views()
    assert by[2] > by[1] + 0.3
    spread = {k: sum(o.spread_deg for o in r.objects.values()) for k, r in ev.results.items()}
    assert spread[2] < spread[1]
    js = ev.to_json()
    assert js["views"] == 2 and js["groups"] == 4 and list(js["by_views"]) == ["1", "2"]
    assert set(js["paired_views"]) == {"2 - 1"}
    assert js["paired_views"]["2 - 1"]["mean"] == pytest.approx(by[2] - by[1])
    # Eq. 4's product of N marginals is over-confident, and fusing views compounds it (issue 32)
    ind = evaluate_views(groups, 2, approx="independent", seed=0, **FAST).mean_ll_by_views()
    assert ind[2] - ind[1] < by[2] - by[1]


def test_the_fused_frame_is_the_first_camera(groups):
    g = groups[0]
    R, t = g.relative_cameras()
    assert torch.equal(R[0], torch.eye(3, dtype=torch.float64)) and not t[0].any()
    # the second view's camera maps the first view's truth onto its own annotation (the crops hold float32)
    torch.testing.assert_close(R[1] @ g.cases[0].R, g.cases[1].R, atol=1e-6, rtol=0)
    torch.testing.assert_close(R[1] @ g.cases[0].t + t[1], g.cases[1].t, atol=1e-6, rtol=0)
    assert torch.equal(g.prior_position(1), g.cases[0].t_est)
    assert torch.equal(g.prior_position(2, true_position=True), g.cases[0].t)
    with pytest.raises(ValueError, match="k: the group has 2 views, got k = 3"):
        g.views(3)
    with pytest.raises(ValueError, match="views: 3 views asked, but a group has only 2"):
        evaluate_views(groups, 3, **FAST)
    with pytest.raises(ValueError, match="groups: empty"):
        evaluate_views([], 1)
    d = fused_distribution_for(g, 2, 2, translation_steps=3)
    assert d.recursion == 2 and abs(float(d.mass.sum()) - 1.0) < 1e-5


def test_relocating_the_grid_leaves_one_view_alone_and_keeps_two_normalised(groups):
    g = groups[0]
    kw = dict(translation_steps=3)
    one = fused_distribution_for(g, 1, 2, relocate=True, **kw)
    assert torch.equal(one.log_density, fused_distribution_for(g, 1, 2, relocate=False, **kw).log_density)
    two = fused_distribution_for(g, 2, 2, relocate=True, **kw)
    assert abs(float(two.mass.sum()) - 1.0) < 1e-5
    # true_position needs no estimate: the same grid either way
    truth = fused_distribution_for(g, 2, 2, true_position=True, relocate=True, **kw)
    assert torch.equal(truth.log_density,
                       fused_distribution_for(g, 2, 2, true_position=True, relocate=False, **kw).log_density)


def test_the_fused_tau_is_fitted_per_number_of_views_as_evaluate_views_scores_it(groups):
    fits = fit_fused_tau(groups, 2, taus=(16.0, 4.0), seed=0, **FAST)
    assert set(fits) == {1, 2}
    by_tau = {t: evaluate_views(groups, 2, approx=Tau(t), seed=0, **FAST) for t in (4.0, 16.0)}
    for k, fit in fits.items():
        assert fit.taus == (4.0, 16.0) and fit.n_cases == len(groups)
        assert fit.mean_ll == pytest.approx([by_tau[t].results[k].mean_ll for t in (4.0, 16.0)], abs=1e-12)
        assert fit.tau_mean_ll == max((4.0, 16.0), key=lambda t: by_tau[t].results[k].mean_ll)  # no vertex
    # one approximation per number of views: each k scored as a run with that approximation alone
    mixed = evaluate_views(groups, 2, approx={1: Tau(4.0), 2: Tau(16.0)}, seed=0, **FAST)
    assert mixed.results[1].mean_ll == pytest.approx(by_tau[4.0].results[1].mean_ll, abs=1e-12)
    assert mixed.results[2].mean_ll == pytest.approx(by_tau[16.0].results[2].mean_ll, abs=1e-12)
    with pytest.raises(ValueError, match=r"approx: a mapping .* missing \[2\]"):
        evaluate_views(groups, 2, approx={1: Tau(4.0)}, **FAST)
    with pytest.raises(ValueError, match="taus: empty"):
        fit_fused_tau(groups, 2, taus=(), **FAST)
    with pytest.raises(ValueError, match="taus: expected positive numbers"):
        fit_fused_tau(groups, 2, taus=(-1.0,), **FAST)


def test_evaluate_views_writes_views_and_by_views(mv_root, tmp_path, capsys, groups):
    from kipode.cli import main

    out = tmp_path / "mv.json"
    rc = main(["evaluate", "--views", "2", "--dataset", str(mv_root), "--oracle", "1.5", "--recursion", "2",
               "--translation-steps", "3", "--seed", "1", "--json", str(out), "--no-progress"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "1 .. 2 views fused" in printed and "paired 2 - 1" in printed
    js = json.loads(out.read_text())
    assert js["views"] == 2 and js["groups"] == 4 and js["cameras"] == "dataset"
    assert list(js["by_views"]) == ["1", "2"]
    for block in js["by_views"].values():
        assert {"mean_ll", "mean_ll_ci", "coverage", "coverage_ci", "spread_deg", "spread_deg_ci",
                "objects"} <= set(block)
        assert block["mean_ll_ci"][0] <= block["mean_ll"] <= block["mean_ll_ci"][1]
    assert js["mean_ll"] == js["by_views"]["2"]["mean_ll"]  # the headline is all K views fused
    assert list(js["approximations"]) == ["coupled"] and js["approximations"]["coupled"]["views"] == 2
    # the command's one-view numbers are the library's on the same crops
    lib = evaluate_views(groups, 2, seed=1, **FAST).to_json()
    assert js["by_views"]["1"]["mean_ll"] == pytest.approx(lib["by_views"]["1"]["mean_ll"], abs=1e-6)
    assert js["by_views"]["2"]["mean_ll"] == pytest.approx(lib["by_views"]["2"]["mean_ll"], abs=1e-6)


def test_evaluate_views_bad_inputs_name_the_flag_or_file(mv_root, tmp_path, capsys):
    from kipode.cli import main

    single = tmp_path / "single"
    write_dataset(single, [make_object("box")], split="test", n_images=1, progress=False, width=160,
                  height=120, K=K_SMALL, size_px=(50.0, 70.0))
    cases = [
        (["--views", "0", "--dataset", str(mv_root)], "--views: must be a positive int"),
        (["--views", "2", "--dataset", str(single)], "--cameras dataset: .*scene_camera.json: image 0 has no "
                                                      "camera pose"),
        (["--views", "2", "--dataset", str(single), "--cameras", "objects"], "no object instance is seen"),
        (["--cameras", "objects", "--dataset", str(mv_root)], "--cameras: only with --views K > 1"),
        (["--views", "2", "--dataset", str(mv_root), "--approx", "calibrated"],
         "--approx calibrated: not with"),
        (["--views", "2", "--dataset", str(mv_root), "--oracle-pose-noise", "5"],
         "--oracle-pose-noise: not with"),
        (["--views", "2", "--dataset", str(tmp_path / "missing")], "--dataset: .*missing is not a folder"),
    ]
    for argv, match in cases:
        rc = main(["evaluate", "--oracle", "1.5", "--recursion", "0", "--translation-steps", "3",
                   "--no-progress", *argv])
        assert rc == 2, argv
        err = capsys.readouterr().err
        assert re.search(match, err), (argv, err)


def test_the_cached_multiview_test_set_is_written_once(tmp_path):
    root = synthetic_multiview_test_set(4, 1, 2, objects=["box"], width=160, height=120, K=K_SMALL,
                                        cache_dir=tmp_path, progress=False)
    assert (root / ".complete").exists() and root.parent == tmp_path and "v2" in root.name
    ds = BopDataset(root, split="test")
    assert len(group_records(ds.records, 2, cameras=scene_cameras(ds))) >= 1  # one box seen in both views
    stamp = (root / ".complete").stat().st_mtime_ns
    assert synthetic_multiview_test_set(4, 1, 2, objects=["box"], width=160, height=120, K=K_SMALL,
                                        cache_dir=tmp_path, progress=False) == root
    assert (root / ".complete").stat().st_mtime_ns == stamp
    with pytest.raises(ValueError, match="objects: unknown"):
        synthetic_multiview_test_set(4, 1, 2, objects=["teapot"], cache_dir=tmp_path)
    with pytest.raises(ValueError, match="views: must be a positive int"):
        synthetic_multiview_test_set(4, 1, 0, cache_dir=tmp_path)
