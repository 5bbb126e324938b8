"""Multi-view data: static table-top scenes seen by K cameras, in the BOP format; the cameras of a dataset.

The scheme. A multi-view scene is drawn once, in a world frame whose plane ``z = 0`` is the table
(:func:`kipode.data.scenes.sample_table_world`: the objects stand upright in a cluster, distractors
around it), and seen by ``views`` cameras around it (:func:`kipode.data.scenes.table_cameras`:
azimuths about ``360 / views`` degrees apart, all looking at one point of the cluster). Nothing in
the scene moves between the views; each view has its own background, light and ambient share, as a
photograph of the same table from another side would. Scene ``s`` is drawn from
``numpy.random.default_rng([seed, s])`` and its view ``k`` from ``default_rng([seed, s, k])``, so
a set is reproducible from its seed, and an interrupted write resumes without loss: views whose
annotations and rgb file exist are skipped, and the settings are kept in
``{split}/kipode_multiview.json`` so a resume with other settings fails loudly.

Files. One BOP scene folder per scene, its image ``k`` the view of camera ``k``; everything
:func:`kipode.data.synthetic.write_dataset` writes (``rgb/``, ``mask/``, ``mask_visib/``,
``scene_gt.json``, ``scene_gt_info.json``, ``models/``, ``camera.json``; the writer's own
:func:`kipode.data.synthetic.write_annotated_image`), and in ``scene_camera.json``, beside
``cam_K``, each camera's pose as BOP stores it: ``cam_R_w2c`` (9 floats, row-major) and
``cam_t_w2c`` (3 floats, mm), ``x_cam = cam_R_w2c @ x_world + cam_t_w2c``. The annotations are
consistent with them: ``cam_R_m2c = cam_R_w2c @ world_R_obj``, ``cam_t_m2c = cam_R_w2c @ world_t_obj +
cam_t_w2c``. ``scene_world.json`` (kipode's, not BOP's) records each annotated object's world pose
(``world_R_obj`` row-major, ``world_t_obj`` mm), in the order of ``scene_gt.json``'s entries. The
reader (:class:`kipode.data.bop.BopDataset`) exposes the camera's pose as ``record.cam_R_w2c`` and
``record.cam_t_w2c`` (metres).

The cameras of a dataset (:func:`scene_cameras`): read from ``scene_camera.json``, or, for a real
dataset whose test images are views of one static scene (LM-O), derived from the objects' ground
truth, ``cam_k_T_world = cam_k_T_obj @ inv(cam_ref_T_obj)`` (world := the scene's first image's
camera). Some LM-O frames' annotations disagree with the others, so the camera of an image is the
consensus of its objects (:func:`cameras_from_objects`): the candidate that most other objects agree
with, averaged over those that agree.

Instances across views (:func:`group_records`): records of one object in one scene are the same
instance seen from each camera; an object shown more than once in a scene is not grouped (its
instances would need matching across views).

Example:
    >>> import tempfile
    >>> from kipode.objects import make_object
    >>> root = tempfile.mkdtemp()
    >>> info = write_multiview_dataset(root, [make_object("box")], scenes=1, views=2, width=160, height=120,
    ...                                K=[[266.7, 0, 79.5], [0, 266.9, 59.5], [0, 0, 1]], progress=False)
    >>> info["n_images"], info["n_written"]
    (2, 2)
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from kipode.data.bop import BopDataset
from kipode.data.bop_io import read_json, write_json_atomic
from kipode.data.scenes import TableCapture, sample_table_world, table_cameras
from kipode.data.synthetic import (
    BACKGROUNDS,
    DEPTH_SCALE,
    YCBV_K,
    dataset_objects,
    write_annotated_image,
    write_models,
)
from kipode.data.testset import TEST_SEED_OFFSET, cache_root, cached_dataset, object_names
from kipode.objects import ObjectModel, default_objects, make_object
from kipode.rendering import random_light, render_scene
from kipode.so3 import project_to_so3

__all__ = ["MULTIVIEW_CAPTURE", "MULTIVIEW_SEED_OFFSET", "CAMERA_SOURCES", "MultiviewScene",
           "sample_multiview_scene", "write_multiview_dataset", "synthetic_multiview_test_set",
           "scene_cameras", "cameras_from_objects", "group_records"]

#: The cameras and the scene of kipode's multi-view sets: cameras 0.6 to 1.2 m from the cluster, 15 to
#: 65 degrees above the table, the objects within 15 cm of its centre (so that all of them are in
#: the 640 x 480 YCB-V frame from every side).
MULTIVIEW_CAPTURE = TableCapture(distance=(0.6, 1.2), elevation_deg=(15.0, 65.0), roll_deg=5.0, tilt_deg=3.0,
                                 cluster_radius=0.15, in_front=(0, 0))
#: Added to the user's seed for synthetic multi-view *test* scenes (beside the single-view test sets'
#: :data:`kipode.data.testset.TEST_SEED_OFFSET`), so ``--seed 1`` renders no training image.
MULTIVIEW_SEED_OFFSET = TEST_SEED_OFFSET + 500_000
#: Where :func:`scene_cameras` reads the cameras' poses from.
CAMERA_SOURCES = ("dataset", "objects")
_SETTINGS_FILE = "kipode_multiview.json"
_Camera = tuple[np.ndarray, np.ndarray]  # (cam_R_world (3, 3), cam_t_world (3,) metres)
_MIN_DEPTH = 0.05  # metres: every vertex of an annotated object lies at least this far in front of a camera


@functools.cache
def _distractor_pool() -> list[ObjectModel]:
    """The clutter objects: kipode's procedural ones (built once per process)."""
    return default_objects()


@dataclass(frozen=True, eq=False)
class MultiviewScene:
    """One static scene and its cameras.

    Attributes:
        chosen: indices into the objects list of the annotated objects, in annotation order.
        world_R_obj: ``(n, 3, 3)`` float64 their rotations in the world.
        world_t_obj: ``(n, 3)`` float64 their positions in the world, metres.
        cam_R_world: ``(V, 3, 3)`` float64 the cameras' rotations, ``x_cam = cam_R_world @ x_world +
            cam_t_world``.
        cam_t_world: ``(V, 3)`` float64 the cameras' translations, metres.
        clutter: ``[(mesh, world_R (3, 3), world_t (3,))]`` the unannotated distractors.
    """

    chosen: tuple[int, ...]
    world_R_obj: np.ndarray
    world_t_obj: np.ndarray
    cam_R_world: np.ndarray
    cam_t_world: np.ndarray
    clutter: tuple = ()

    @property
    def views(self) -> int:
        """The number of cameras ``V``."""
        return int(self.cam_R_world.shape[0])

    def poses_in_camera(self, k: int) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """``[(j, cam_R_obj, cam_t_obj)]`` of the annotated objects in camera ``k``:
        ``cam_R_obj = cam_R_world @ world_R_obj``, ``cam_t_obj = cam_R_world @ world_t_obj + cam_t_world``."""
        R_c, t_c = self.cam_R_world[k], self.cam_t_world[k]
        return [(j, R_c @ R, R_c @ t + t_c)
                for j, R, t in zip(self.chosen, self.world_R_obj, self.world_t_obj)]


def _in_front(meshes, world_R, world_t, cam_R, cam_t) -> bool:
    """Every vertex of every mesh at least :data:`_MIN_DEPTH` in front of the camera."""
    for m, R, t in zip(meshes, world_R, world_t):
        z = (np.asarray(m.vertices) @ (cam_R @ R).T + (cam_R @ t + cam_t))[:, 2]
        if float(z.min()) < _MIN_DEPTH:
            return False
    return True


def sample_multiview_scene(rng: np.random.Generator, objects: Sequence[ObjectModel], views: int,
                           capture: TableCapture = MULTIVIEW_CAPTURE, *,
                           objects_per_scene: tuple[int, int] = (1, 3),
                           distractors: tuple[int, int] = (0, 2)) -> MultiviewScene:
    """Draw one static table-top scene of some of ``objects`` and ``views`` cameras around it.

    Draws, in order: the number of annotated objects (uniform in ``objects_per_scene``, at most
    ``len(objects)``), which ones, the distractors (kipode's procedural objects), their world poses
    (:func:`kipode.data.scenes.sample_table_world`) and the cameras
    (:func:`kipode.data.scenes.table_cameras`), redrawn (up to 50 times) until every annotated
    object lies in front of every camera.

    Args:
        rng: the generator every draw comes from.
        objects: the objects to choose from.
        views: the number of cameras, ``>= 1``.
        capture: the scene's and the cameras' ranges.
        objects_per_scene: inclusive range of annotated objects.
        distractors: inclusive range of unannotated distractors.

    Returns:
        A :class:`MultiviewScene`.
    """
    n_obj = len(objects)
    lo, hi = objects_per_scene
    k = int(rng.integers(lo, min(hi, n_obj) + 1))
    chosen = [int(j) for j in rng.choice(n_obj, size=k, replace=False)]
    pool = _distractor_pool()
    clutter = [pool[int(rng.integers(len(pool)))].mesh
               for _ in range(int(rng.integers(distractors[0], distractors[1] + 1)))]
    meshes = [objects[j].mesh for j in chosen]
    placed, others = sample_table_world(rng, meshes, clutter, capture)
    world_R = np.stack([R for R, _ in placed])
    world_t = np.stack([t for _, t in placed])
    for _ in range(50):
        cam_R, cam_t = table_cameras(rng, views, capture)
        if all(_in_front(meshes, world_R, world_t, cam_R[v], cam_t[v]) for v in range(views)):
            break
    else:
        raise RuntimeError("sample_multiview_scene: no camera set of 50 drawn saw every object from the "
                           "front; "
                           "widen capture.distance")
    return MultiviewScene(tuple(chosen), world_R, world_t, cam_R, cam_t,
                          tuple((m, R, t) for m, (R, t) in zip(clutter, others)))


def _render_view(scene: MultiviewScene, k: int, objects, K, width, height, background, rng):
    """Camera ``k``'s frame of ``scene``: its background, light and ambient share drawn from ``rng``."""
    R_c, t_c = scene.cam_R_world[k], scene.cam_t_world[k]
    poses = scene.poses_in_camera(k)
    meshes = [objects[j].mesh for j, _, _ in poses] + [m for m, _, _ in scene.clutter]
    Rs = [R for _, R, _ in poses] + [R_c @ R for _, R, _ in scene.clutter]
    ts = [t for _, _, t in poses] + [R_c @ t + t_c for _, _, t in scene.clutter]
    bg = BACKGROUNDS[background](rng, width, height)
    out = render_scene(meshes, Rs, ts, K, width, height, background=bg, light=random_light(rng),
                       ambient=float(rng.uniform(0.2, 0.55)))
    return poses, out


def _check_range(value, name: str, low: int) -> tuple[int, int]:
    if len(value) != 2 or not low <= int(value[0]) <= int(value[1]):
        raise ValueError(f"{name}: need {low} <= low <= high, got {value!r}")
    return int(value[0]), int(value[1])


def _flush(files: dict, data: dict) -> None:
    for name, path in files.items():  # keys sorted numerically, as bop_toolkit writes them
        write_json_atomic(path, {k: data[name][k] for k in sorted(data[name], key=int)})


def write_multiview_dataset(root, objects: Sequence[ObjectModel] | None = None, *, scenes: int = 10,
                            views: int = 4, seed: int = 0, split: str = "test", width: int = 640,
                            height: int = 480, K=None, objects_per_scene: tuple[int, int] = (1, 3),
                            distractors: tuple[int, int] = (0, 2), background: str = "simple",
                            capture: TableCapture | None = None, image_format: str = "jpg",
                            write_depth: bool = False, progress: bool = True) -> dict:
    """Render a synthetic multi-view BOP dataset: ``scenes`` static scenes, each seen by ``views`` cameras.

    Scene ``s`` is the folder ``{split}/{s:06d}``; its image ``k`` is camera ``k``'s view, with the
    camera's pose in ``scene_camera.json`` (``cam_R_w2c``, ``cam_t_w2c`` in mm) and the objects'
    world poses in ``scene_world.json``. Resumable (a resume may raise ``scenes`` to add scenes) and
    reproducible from ``seed`` (see the module's docstring).

    Args:
        root: the dataset folder (created if needed).
        objects: the objects to show (default: :func:`kipode.objects.default_objects`).
        scenes: the number of scenes, ``>= 1``.
        views: the cameras per scene, ``>= 1``.
        seed: the seed everything is drawn from.
        split: the split folder's name.
        width, height: image size, pixels.
        K: ``(3, 3)`` intrinsics of every camera (default YCB-V's, :data:`kipode.data.synthetic.YCBV_K`,
            which fits 640 x 480).
        objects_per_scene: inclusive range of annotated objects per scene (each at most once).
        distractors: inclusive range of unannotated procedural objects standing around them.
        background: ``"simple"``, ``"clutter"`` or ``"photo"`` (:data:`kipode.data.synthetic.BACKGROUNDS`).
        capture: the scene's and the cameras' ranges (default :data:`MULTIVIEW_CAPTURE`).
        image_format: ``"jpg"`` (quality 95) or ``"png"``.
        write_depth: also write ``depth/`` (uint16 png, ``DEPTH_SCALE`` mm per unit).
        progress: show a progress bar and print a summary.

    Returns:
        dict with ``root``, ``split``, ``scenes``, ``views``, ``n_images``, ``n_written`` (this call),
        ``n_instances``, ``seconds``.

    Raises:
        ValueError: naming the argument; or naming the settings file when ``root`` holds a set made
            with other settings.
    """
    t_start = time.perf_counter()
    root = Path(root)
    objects = dataset_objects(objects)
    for name, v in (("scenes", scenes), ("views", views)):
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
            raise ValueError(f"{name}: must be a positive int, got {v!r}")
    objects_per_scene = _check_range(objects_per_scene, "objects_per_scene", 1)
    distractors = _check_range(distractors, "distractors", 0)
    if background not in BACKGROUNDS:
        raise ValueError(f"background: must be one of {sorted(BACKGROUNDS)}, got {background!r}")
    if image_format not in ("jpg", "png"):
        raise ValueError(f"image_format: must be 'jpg' or 'png', got {image_format!r}")
    capture = MULTIVIEW_CAPTURE if capture is None else capture
    if not isinstance(capture, TableCapture):
        raise ValueError(f"capture: must be a kipode.data.scenes.TableCapture, got {type(capture).__name__}")
    K = YCBV_K if K is None else np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.allclose(K[2], [0, 0, 1]):
        raise ValueError(f"K: must be a (3, 3) pinhole matrix with last row (0, 0, 1), got {K.tolist()}")
    if not (isinstance(width, int | np.integer) and isinstance(height, int | np.integer) and width > 0
            and height > 0):
        raise ValueError(f"width, height: must be positive ints, got {width!r}, {height!r}")

    settings = {"kind": "multiview", "split": split, "seed": int(seed), "views": int(views),
                "width": int(width), "height": int(height), "cam_K": [float(x) for x in K.reshape(-1)],
                "objects": {str(o.obj_id): o.name for o in objects},
                "objects_per_scene": list(objects_per_scene), "distractors": list(distractors),
                "background": background, "image_format": image_format, "write_depth": bool(write_depth),
                "capture": {k: list(v) if isinstance(v, tuple) else v
                            for k, v in dataclasses.asdict(capture).items()}}
    settings_path = root / split / _SETTINGS_FILE
    if settings_path.exists():
        old = read_json(settings_path)
        if old != settings:
            diff = sorted(k for k in set(old) | set(settings) if old.get(k) != settings.get(k))
            raise ValueError(f"{settings_path}: {root / split} holds a multi-view set made with other "
                             "settings "
                             f"(differing: {diff}); choose another root or split, or delete it")
    (root / split).mkdir(parents=True, exist_ok=True)
    write_models(root, objects)
    write_json_atomic(root / "camera.json", {
        "cx": float(K[0, 2]), "cy": float(K[1, 2]), "depth_scale": DEPTH_SCALE, "fx": float(K[0, 0]),
        "fy": float(K[1, 1]), "height": int(height), "width": int(width)})
    write_json_atomic(settings_path, settings)

    n_written = n_instances = 0
    bar = tqdm(total=int(scenes) * int(views), desc=f"{root.name}/{split}", disable=not progress, unit="img")
    for s in range(int(scenes)):
        folder = root / split / f"{s:06d}"
        for sub in ("rgb", "mask", "mask_visib") + (("depth",) if write_depth else ()):
            (folder / sub).mkdir(parents=True, exist_ok=True)
        files = {name: folder / f"{name}.json" for name in ("scene_gt", "scene_camera", "scene_gt_info")}
        data = {name: (read_json(p) if p.exists() else {}) for name, p in files.items()}
        for name, d in data.items():
            if not isinstance(d, dict):
                raise ValueError(f"{files[name]}: expected a JSON object keyed by image id")
        todo = [k for k in range(int(views))
                if not (all(str(k) in d for d in data.values())
                        and (folder / "rgb" / f"{k:06d}.{image_format}").exists())]
        n_instances += sum(len(data["scene_gt"][str(k)]) for k in range(int(views)) if k not in todo)
        bar.update(int(views) - len(todo))
        if not todo:
            continue
        scene = sample_multiview_scene(np.random.default_rng([int(seed), s]), objects, int(views), capture,
                                       objects_per_scene=objects_per_scene, distractors=distractors)
        write_json_atomic(folder / "scene_world.json", {"objects": [
            {"obj_id": int(objects[j].obj_id), "world_R_obj": [float(x) for x in R.reshape(-1)],
             "world_t_obj": [float(x) for x in t * 1000.0]}
            for j, R, t in zip(scene.chosen, scene.world_R_obj, scene.world_t_obj)]})
        for k in todo:
            poses, out = _render_view(scene, k, objects, K, int(width), int(height), background,
                                      np.random.default_rng([int(seed), s, k]))
            gt, gt_info = write_annotated_image(folder, k, objects, poses, out, K, image_format=image_format,
                                                write_depth=write_depth)
            data["scene_gt"][str(k)] = gt
            data["scene_gt_info"][str(k)] = gt_info
            data["scene_camera"][str(k)] = {
                "cam_K": [float(x) for x in K.reshape(-1)],
                "cam_R_w2c": [float(x) for x in scene.cam_R_world[k].reshape(-1)],
                "cam_t_w2c": [float(x) for x in scene.cam_t_world[k] * 1000.0], "depth_scale": DEPTH_SCALE}
            n_written += 1
            n_instances += len(gt)
            bar.update(1)
        _flush(files, data)
    bar.close()
    seconds = time.perf_counter() - t_start
    info = {"root": str(root), "split": split, "scenes": int(scenes), "views": int(views),
            "n_images": int(scenes) * int(views), "n_written": n_written, "n_instances": n_instances,
            "seconds": seconds}
    if progress:
        print(f"{root / split}: {scenes} scenes x {views} views ({n_written} new images), {n_instances} "
              f"object instances, {seconds:.1f} s")
    return info


# --------------------------------------------------------------------------- instances across views


def _angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))  # clamped: rounding pushes |c| past 1


def group_records(records: Sequence, views: int = 1, *, cameras: Mapping | None = None,
                  rotation_tol_deg: float = 1.0, translation_tol: float = 0.01) -> list[list[int]]:
    """Indices of the records that show one object instance from different cameras, ``views`` or more each.

    Records of one ``obj_id`` in one scene are one instance (a static scene); each group lists them
    by image id. An object with two records in one image is not grouped (ambiguous across views).
    With ``cameras``, each record's world pose ``inv(cam_T_world) @ cam_T_obj`` must agree with the
    group's: the records that agree with the most others (within ``rotation_tol_deg`` and
    ``translation_tol``) are kept, the rest left out. A real scene's object that was moved or
    mis-annotated in some frames (LM-O has both) thus keeps only the views in which it stood still.

    Args:
        records: BOP records (``scene_id``, ``im_id``, ``obj_id``, ``R``, ``t``), e.g. a ``BopDataset``'s.
        views: keep groups of at least this many records.
        cameras: ``(scene_id, im_id) -> (cam_R_world, cam_t_world)`` (:func:`scene_cameras`): where
            given, records of images without a camera are left out and the world poses checked.
        rotation_tol_deg, translation_tol: the agreement of two world poses, degrees and metres.

    Returns:
        Lists of record indices, groups ordered by scene then ``obj_id``.
    """
    if isinstance(views, bool) or not isinstance(views, int) or views < 1:
        raise ValueError(f"views: must be a positive int, got {views!r}")
    by: dict[tuple[int, int], list[int]] = {}
    for i, r in enumerate(records):
        if cameras is not None and (int(r.scene_id), int(r.im_id)) not in cameras:
            continue
        by.setdefault((int(r.scene_id), int(r.obj_id)), []).append(i)
    out = []
    for key in sorted(by):
        idx = sorted(by[key], key=lambda i: (int(records[i].im_id), int(records[i].gt_idx)))
        ims = [int(records[i].im_id) for i in idx]
        if len(set(ims)) != len(ims):
            continue
        if cameras is not None and len(idx) > 1:
            world = []
            for i in idx:
                cam = cameras[(key[0], int(records[i].im_id))]
                cam_R, cam_t = (np.asarray(x, dtype=np.float64) for x in cam)
                R, t = np.asarray(records[i].R, dtype=np.float64), np.asarray(records[i].t, dtype=np.float64)
                world.append((cam_R.T @ R, cam_R.T @ (t - cam_t)))  # inv(cam_T_world) @ cam_T_obj
            agree = np.array([[_angle_deg(a[0], b[0]) <= rotation_tol_deg
                               and float(np.linalg.norm(a[1] - b[1])) <= translation_tol for b in world]
                              for a in world])
            best = int(np.argmax(agree.sum(1)))  # the first of the most agreed-with records
            idx = [i for i, ok in zip(idx, agree[best]) if ok]
        if len(idx) >= views:
            out.append(idx)
    return out


# --------------------------------------------------------------------------- cameras of a dataset


def cameras_from_objects(records: Sequence, *, rotation_tol_deg: float = 1.0,
                         translation_tol: float = 0.01) -> dict[tuple[int, int], _Camera]:
    """The cameras of each scene's images from its static objects' ground truth; world := the first image.

    For image ``k`` and each object in both it and the scene's first image (the reference), one
    candidate ``cam_k_T_world = cam_k_T_obj @ inv(cam_ref_T_obj)``. The candidate with the most others
    within ``rotation_tol_deg`` and ``translation_tol`` wins (ties: the smaller summed angle to the
    others), and the camera is the mean of the candidates that agree with it (rotations averaged
    and projected onto SO(3)): a frame whose annotation of one object disagrees with the rest does
    not move the camera. The reference's camera is exactly the identity and zero.

    Args:
        records: every annotated instance (read with ``max_occlusion=None``: an occluded object's
            pose is as good a witness of the camera as a visible one's).
        rotation_tol_deg: candidates closer than this (degrees) agree ...
        translation_tol: ... when their translations also lie within this, metres.

    Returns:
        ``{(scene_id, im_id): (cam_R_world (3, 3), cam_t_world (3,) metres)}`` float64; images that
        share no object with their reference are left out.
    """
    poses: dict[int, dict[int, dict[int, tuple[np.ndarray, np.ndarray]]]] = {}
    for r in records:
        poses.setdefault(int(r.scene_id), {}).setdefault(int(r.im_id), {})[int(r.obj_id)] = (
            np.asarray(r.R, dtype=np.float64), np.asarray(r.t, dtype=np.float64))
    out = {}
    for scene_id, images in poses.items():
        ref_id = min(images)
        ref = images[ref_id]
        out[(scene_id, ref_id)] = (np.eye(3), np.zeros(3))
        for im_id, objs in images.items():
            if im_id == ref_id:
                continue
            cands = []
            for oid in sorted(set(objs) & set(ref)):
                R = objs[oid][0] @ ref[oid][0].T
                cands.append((R, objs[oid][1] - R @ ref[oid][1]))
            if not cands:
                continue
            n = len(cands)
            ang = np.array([[_angle_deg(cands[a][0], cands[b][0]) for b in range(n)] for a in range(n)])
            dist = np.array([[float(np.linalg.norm(cands[a][1] - cands[b][1])) for b in range(n)]
                             for a in range(n)])
            agree = (ang <= rotation_tol_deg) & (dist <= translation_tol)
            best = max(range(n), key=lambda a: (int(agree[a].sum()), -float(ang[a].sum())))
            members = [cands[b] for b in range(n) if agree[best, b]]
            R = project_to_so3(torch.from_numpy(sum(m[0] for m in members))).numpy()
            out[(scene_id, im_id)] = (R, np.mean([m[1] for m in members], axis=0))
    return out


def scene_cameras(dataset: BopDataset, source: str = "dataset") -> dict[tuple[int, int], _Camera]:
    """Every image's camera pose in its scene's world, ``(scene_id, im_id) -> (cam_R_world, cam_t_world)``.

    Args:
        dataset: a :class:`kipode.data.bop.BopDataset`.
        source: ``"dataset"``: ``scene_camera.json``'s ``cam_R_w2c`` / ``cam_t_w2c`` (a multi-view set
            written by :func:`write_multiview_dataset`); ``"objects"``: from the objects' ground truth
            (:func:`cameras_from_objects`, world := each scene's first image; every annotation of the
            split is read, occluded ones included).

    Returns:
        ``{(scene_id, im_id): (cam_R_world (3, 3), cam_t_world (3,) metres)}`` float64, for the images
        of the dataset's records (``"dataset"``) or of its scenes (``"objects"``).

    Raises:
        ValueError: an unknown ``source``; with ``"dataset"``, an image whose ``scene_camera.json``
            entry has no camera pose (naming the file and the image).
    """
    if source not in CAMERA_SOURCES:
        raise ValueError(f"source: must be one of {list(CAMERA_SOURCES)}, got {source!r}")
    if source == "objects":
        scene_ids = sorted({int(r.scene_id) for r in dataset.records})
        everything = BopDataset(dataset.root, split=dataset.split, max_occlusion=None, scene_ids=scene_ids)
        return cameras_from_objects(everything.records)
    out = {}
    for r in dataset.records:
        if r.cam_R_w2c is None or r.cam_t_w2c is None:
            raise ValueError(f"{r.scene_dir / 'scene_camera.json'}: image {r.im_id} has no camera pose "
                             "('cam_R_w2c', 'cam_t_w2c'); write a multi-view set "
                             "(kipode.data.multiview_data.write_multiview_dataset), or derive the cameras "
                             "from the objects' ground truth of a static scene (source='objects')")
        out[(int(r.scene_id), int(r.im_id))] = (np.asarray(r.cam_R_w2c, dtype=np.float64),
                                                np.asarray(r.cam_t_w2c, dtype=np.float64))
    return out


# --------------------------------------------------------------------------- cached test sets


def synthetic_multiview_test_set(seed: int, groups_per_object: int, views: int, *,
                                 objects: Sequence[str] | None = None, width: int = 640, height: int = 480,
                                 K=None, cache_dir: str | os.PathLike | None = None,
                                 progress: bool = True) -> Path:
    """A fresh synthetic multi-view BOP test set made from ``seed``, written once and reused.

    Scenes of one to three of the objects, each seen by ``views`` cameras around it
    (:func:`write_multiview_dataset`, drawn from ``seed + MULTIVIEW_SEED_OFFSET``, never a training
    seed); scenes are added (the writer resumes) until every object has ``groups_per_object``
    instances that pass the paper's filter (at most 95 % occluded) in all ``views`` views. The set
    lives under ``cache_dir`` (default :func:`kipode.data.testset.cache_root`) in a folder named by
    the seed, the sizes and the objects, written to a temporary folder and renamed when complete.

    Args:
        seed: the test set's seed.
        groups_per_object: instances seen in every view, wanted per object.
        views: cameras per scene.
        objects: object names (default: all of :data:`kipode.objects.OBJECT_NAMES`).
        width, height, K: the images' size and intrinsics (default 640 x 480, YCB-V's camera).
        cache_dir: where the set goes.
        progress: show the writer's progress bar.

    Returns:
        The dataset's root folder (``BopDataset(root, split="test")`` reads it).
    """
    objects = object_names(objects)
    for name, v in (("groups_per_object", groups_per_object), ("views", views)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name}: must be a positive int, got {v!r}")
    base = Path(cache_dir) if cache_dir is not None else cache_root()
    size = "" if (width, height, K) == (640, 480, None) else f"-{width}x{height}"
    if K is not None:
        size += "-K" + "_".join(f"{x:g}" for x in np.asarray(K, dtype=np.float64).reshape(-1)[[0, 2, 4, 5]])
    root = base / (f"synthetic-multiview-seed{int(seed)}-n{groups_per_object}-v{views}{size}-"
                   f"{'-'.join(objects)}")

    def write(folder: Path) -> None:
        models = [make_object(n) for n in objects]
        # One to three objects per scene: about two in five scenes show a given object of five.
        scenes = math.ceil(1.5 * groups_per_object * len(models) / 2.0) + 1
        for _ in range(12):
            write_multiview_dataset(folder, models, scenes=scenes, views=views,
                                    seed=int(seed) + MULTIVIEW_SEED_OFFSET, width=width, height=height, K=K,
                                    progress=progress)
            ds = BopDataset(folder, split="test")
            counts: dict[int, int] = {}
            for g in group_records(ds.records, views):
                oid = int(ds.records[g[0]].obj_id)
                counts[oid] = counts.get(oid, 0) + 1
            short = [m.obj_id for m in models if counts.get(m.obj_id, 0) < groups_per_object]
            if not short:
                return
            scenes = math.ceil(scenes * 1.4) + 1
        raise RuntimeError(f"synthetic multi-view test set: objects {short} still have fewer than "
                           f"{groups_per_object} instances seen in all {views} views after {scenes} scenes")

    return cached_dataset(root, write)
