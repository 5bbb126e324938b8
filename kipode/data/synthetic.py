"""Synthetic training and test data, written as a BOP dataset.

Each image shows one to a few of the given objects at uniformly random rotations, at
distances that make them roughly ``size_px`` pixels across, in front of a random background
(smooth noise, gradients, random shapes, stripes) and partly hidden by random occluders
(boxes, spheres and cylinders that are not annotated). Lighting is random per image.

Everything about image ``g`` (its objects, poses, background, light) is drawn from
``numpy.random.default_rng([seed, g])``, so a dataset is reproducible from its seed, and an
interrupted write resumes without loss: images whose annotations and rgb file are already
on disk are skipped, the JSON files are rewritten atomically every ``flush_every`` images,
and the settings are kept in ``kipode_synthetic.json`` so a resume with other settings fails
loudly instead of mixing two datasets.

Files follow the BOP format as bop_toolkit writes it (see :mod:`kipode.data.bop_io`):
``{root}/models/obj_{id:06d}.ply`` + ``models_info.json``, ``{root}/camera.json``, and per scene
``{root}/{split}/{scene_id:06d}/rgb/{im_id:06d}.jpg``, ``mask/`` and ``mask_visib/``
``{im_id:06d}_{gt_idx:06d}.png``, ``scene_gt.json``, ``scene_camera.json``, ``scene_gt_info.json``
(and ``depth/`` when ``write_depth``).

Example:
    >>> import tempfile
    >>> from kipode.objects import make_object
    >>> root = tempfile.mkdtemp()
    >>> info = write_dataset(root, [make_object("can")], n_images=2, width=160, height=120,
    ...                      K=[[266.7, 0, 79.5], [0, 266.9, 59.5], [0, 0, 1]], progress=False)
    >>> info["n_images"], info["n_written"]
    (2, 2)
"""

from __future__ import annotations

import dataclasses
import functools
import multiprocessing
import os
import time
from contextlib import contextmanager
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
import torch
import trimesh
from tqdm.auto import tqdm

from kipode._checks import is_positive_int
from kipode.data.bop_io import read_json, write_image, write_json_atomic, write_ply
from kipode.data.photos import photo_background
from kipode.data.scenes import TableCapture, sample_table_scene
from kipode.objects import OBJECT_NAMES, ObjectModel, default_objects
from kipode.rendering import random_light, render_scene

__all__ = ["YCBV_K", "write_dataset", "default_render_workers", "write_models", "write_annotated_image",
           "dataset_objects", "random_background", "clutter_background", "photo_clutter_background",
           "random_rotation", "bbox_of_mask", "DEPTH_SCALE", "POOL_MIN_IMAGES", "LAYOUTS", "BACKGROUNDS"]

# YCB-V's intrinsics (BOP's camera_uw.json), the default camera, 640 x 480.
YCBV_K = np.array([[1066.778, 0.0, 312.9869], [0.0, 1067.487, 241.3109], [0.0, 0.0, 1.0]])
DEPTH_SCALE = 0.1  # mm per depth unit, as in YCB-V's synthetic training data
_SETTINGS_FILE = "kipode_synthetic.json"
#: Fewer images than this to write in a scene are rendered in the calling process even when
#: ``workers > 1``: the workers' start (imports, first-image caches) costs about 8 s on 2 cores, so
#: there 2 workers were 0.80x one process on 120 images and 1.41x on 480 (break-even near 200).
POOL_MIN_IMAGES = 200


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A rotation ``(3, 3)`` float64 drawn uniformly from ``rng`` (:func:`kipode.so3.random_rotations`)."""
    from kipode.so3 import random_rotations  # here: render workers import healpy only when they draw

    return random_rotations(1, generator=rng, dtype=torch.float64)[0].numpy()


def random_background(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """A random (H, W, 3) uint8 background: smooth noise, a gradient, shapes or stripes."""
    kind = rng.integers(4)
    f32 = np.float32
    if kind == 0:  # smooth colour noise at a random scale
        s = int(rng.integers(4, 40))
        small = rng.random((max(2, height // s), max(2, width // s), 3), dtype=f32)
        img = cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)
        img = (rng.random(3, dtype=f32) * f32(0.6)) + img * f32(rng.uniform(0.3, 0.9))
    elif kind == 1:  # a linear gradient between two colours
        a, b = rng.random(3, dtype=f32), rng.random(3, dtype=f32)
        ang = rng.uniform(0, 2 * np.pi)
        s = (f32(np.cos(ang)) * np.arange(width, dtype=f32)[None, :]
             + f32(np.sin(ang)) * np.arange(height, dtype=f32)[:, None])
        s = (s - s.min()) / max(float(s.max() - s.min()), 1e-6)
        img = a * (1 - s[..., None]) + b * s[..., None]
    elif kind == 2:  # random rectangles, circles and lines on a base colour
        img = np.empty((height, width, 3), dtype=f32)
        img[:] = rng.random(3, dtype=f32)
        for _ in range(int(rng.integers(5, 30))):
            col = tuple(float(c) for c in rng.random(3))
            x, y = int(rng.integers(width)), int(rng.integers(height))
            r = int(rng.integers(5, max(6, width // 4)))
            shape = rng.integers(3)
            if shape == 0:
                cv2.rectangle(img, (x, y), (x + r, y + int(rng.integers(5, r + 6))), col, -1)
            elif shape == 1:
                cv2.circle(img, (x, y), r // 2, col, -1)
            else:
                cv2.line(img, (x, y), (int(rng.integers(width)), int(rng.integers(height))), col,
                         int(rng.integers(1, 8)))
    else:  # stripes or a checkerboard
        period = f32(rng.uniform(8, 80))
        ang = rng.uniform(0, np.pi)
        xx = np.arange(width, dtype=f32)[None, :]
        yy = np.arange(height, dtype=f32)[:, None]
        c, sn = f32(np.cos(ang)), f32(np.sin(ang))
        m = np.floor((c * xx + sn * yy) / period) % 2
        if rng.random() < 0.5:
            m = np.abs(m - (np.floor((-sn * xx + c * yy) / period) % 2))
        a, b = rng.random(3, dtype=f32), rng.random(3, dtype=f32)
        img = a * (1 - m[..., None]) + b * m[..., None]
    img = img * f32(255.0)
    std = rng.uniform(0, 10.0)  # pixel noise, in grey levels
    if std > 0.5:
        # cv2's generator is much faster than numpy's here; seed it from ours (reproducible).
        noise = np.empty(img.shape, dtype=f32)
        cv2.setRNGSeed(int(rng.integers(2**31 - 1)))
        cv2.randn(noise, 0.0, float(std))
        img += noise
    return np.clip(img, 0, 255).astype(np.uint8)


def clutter_background(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """A busy (H, W, 3) uint8 background, closer to a real desk than :func:`random_background`.

    A :func:`random_background` base under 40 to 160 shapes at every scale (filled and outlined
    rectangles, ellipses, thick lines), a few pasted patches of other random backgrounds (textures
    cut at random), then a slight blur: edges and textures everywhere, so that a network cannot
    find the object as "the only thing that is not flat".
    """
    img = random_background(rng, width, height).astype(np.float32)
    for _ in range(int(rng.integers(40, 161))):
        col = tuple(float(c) for c in rng.integers(0, 256, 3))
        x, y = int(rng.integers(width)), int(rng.integers(height))
        r = int(rng.integers(3, max(4, width // 3)) * rng.uniform(0.2, 1.0)) + 2
        thick = -1 if rng.random() < 0.6 else int(rng.integers(1, 6))
        shape = rng.integers(3)
        if shape == 0:
            cv2.rectangle(img, (x, y), (x + r, y + int(rng.integers(2, r + 3))), col, thick)
        elif shape == 1:
            axes = (r // 2 + 1, int(rng.integers(1, r // 2 + 2)))
            cv2.ellipse(img, (x, y), axes, float(rng.uniform(0, 180)), 0, 360, col, thick)
        else:
            cv2.line(img, (x, y), (int(rng.integers(width)), int(rng.integers(height))), col,
                     int(rng.integers(1, 10)))
    for _ in range(int(rng.integers(1, 5))):  # patches of texture
        pw, ph = int(rng.integers(width // 8, width // 2)), int(rng.integers(height // 8, height // 2))
        x, y = int(rng.integers(0, width - pw)), int(rng.integers(0, height - ph))
        img[y:y + ph, x:x + pw] = random_background(rng, pw, ph)
    k = int(rng.integers(0, 3)) * 2 + 1
    if k > 1:
        img = cv2.GaussianBlur(img, (k, k), 0)
    return np.clip(img, 0, 255).astype(np.uint8)


@functools.cache
def _distractor_objects() -> list[ObjectModel]:
    """The clutter objects: kipode's procedural ones (built once per process)."""
    return default_objects()


def photo_clutter_background(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """A background of real photographs (:func:`kipode.data.photos.photo_background`): 60 % of the
    time a photograph under a few pasted patches of other photographs, else a
    :func:`clutter_background` with photographs pasted into it. Never a test image of any dataset."""
    if rng.random() < 0.6:
        img = photo_background(rng, width, height)
        n_patches = int(rng.integers(0, 4))
    else:
        img = clutter_background(rng, width, height)
        n_patches = int(rng.integers(2, 7))
    for _ in range(n_patches):
        pw, ph = (int(rng.integers(max(2, width // 10), max(3, width // 2))),
                  int(rng.integers(max(2, height // 10), max(3, height // 2))))
        x, y = int(rng.integers(0, width - pw + 1)), int(rng.integers(0, height - ph + 1))
        img[y:y + ph, x:x + pw] = photo_background(rng, pw, ph)
    return img


#: The backgrounds :func:`write_dataset` can draw.
BACKGROUNDS = {"simple": random_background, "clutter": clutter_background, "photo": photo_clutter_background}
#: The scene layouts :func:`write_dataset` can draw: objects floating at uniform rotations, or standing
#: on a table (:mod:`kipode.data.scenes`).
LAYOUTS = ("free", "table")


def _random_occluder(rng: np.random.Generator) -> trimesh.Trimesh:
    size = rng.uniform(0.02, 0.07)
    kind = rng.integers(3)
    if kind == 0:
        mesh = trimesh.creation.box(extents=rng.uniform(0.3, 1.0, 3) * size)
    elif kind == 1:
        mesh = trimesh.creation.icosphere(subdivisions=1, radius=size / 2)
    else:
        mesh = trimesh.creation.cylinder(radius=size * rng.uniform(0.15, 0.5), height=size, sections=12)
    if mesh.volume < 0:
        mesh.invert()
    colours = np.concatenate([rng.integers(0, 256, (len(mesh.faces), 3)), np.full((len(mesh.faces), 1), 255)],
                             axis=1)
    if rng.random() < 0.6:  # mostly one colour with a little variation
        base = rng.integers(0, 256, 3)
        colours[:, :3] = np.clip(base + rng.integers(-20, 21, (len(mesh.faces), 3)), 0, 255)
    mesh.visual = trimesh.visual.ColorVisuals(mesh=mesh, face_colors=colours.astype(np.uint8))
    return mesh


def bbox_of_mask(mask: np.ndarray) -> list[int]:
    """BOP box ``[x, y, w, h]`` (pixels) of a boolean mask; ``[-1, -1, -1, -1]`` if it is empty."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]


def _bbox_of_projection(mesh: trimesh.Trimesh, R, t, K) -> list[int]:
    """BOP box of the object's whole silhouette, even beyond the image (like bop_toolkit's bbox_obj)."""
    P = np.asarray(mesh.vertices) @ R.T + t
    uvw = P @ K.T
    u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
    x0, y0 = int(np.ceil(u.min())), int(np.ceil(v.min()))
    x1, y1 = int(np.floor(u.max())), int(np.floor(v.max()))
    return [x0, y0, max(x1 - x0 + 1, 0), max(y1 - y0 + 1, 0)]


def dataset_objects(objects: list[ObjectModel] | None) -> list[ObjectModel]:
    """The objects a writer renders: ``objects`` as a list (default: kipode's five), at least one, with
    distinct ``obj_id`` (a BOP dataset names each object by its id).

    Raises:
        ValueError: no object, or two with one ``obj_id``.
    """
    objects = default_objects() if objects is None else list(objects)
    if not objects:
        raise ValueError("objects: need at least one object")
    ids = [o.obj_id for o in objects]
    if len(set(ids)) != len(ids):
        raise ValueError(f"objects: obj_ids must be distinct, got {ids}")
    return objects


def default_render_workers() -> int:
    """Processes :func:`write_dataset` should render with on this machine: its CPU count, at most 8."""
    return max(1, min(8, os.cpu_count() or 1))


def write_models(root, objects: list[ObjectModel]) -> Path:
    """Write ``models/obj_{id:06d}.ply`` (mm, vertex colours or texture) and ``models_info.json``."""
    models = Path(root) / "models"
    models.mkdir(parents=True, exist_ok=True)
    info = {}
    for o in objects:
        write_ply(models / f"obj_{o.obj_id:06d}.ply", o.mesh)
        info[str(o.obj_id)] = o.models_info
    write_json_atomic(models / "models_info.json", info)
    write_json_atomic(models / "kipode_objects.json", {str(o.obj_id): o.name for o in objects})
    return models


def _primitive_occluders(rng, objects, poses, occluders) -> list:
    """Unannotated boxes, spheres and cylinders, each in front of a random annotated object."""
    occ = []
    for _ in range(int(rng.integers(occluders[0], occluders[1] + 1))):
        j, _, t_target = poses[int(rng.integers(len(poses)))]
        mesh = _random_occluder(rng)
        radius = objects[j].models_info["diameter"] / 2000.0
        # In front of the target, shifted sideways by up to about its radius.
        z = t_target[2] - radius - rng.uniform(0.05, 0.3)
        z = max(z, 0.2)
        shift = rng.uniform(-1.2, 1.2, 2) * radius
        t = np.array([t_target[0] + shift[0], t_target[1] + shift[1], 0.0])
        t[:2] *= z / t_target[2]
        t[2] = z
        occ.append((mesh, random_rotation(rng), t))
    return occ


def _sample_table(rng, objects, objects_per_image, occluders, distractors, capture: TableCapture):
    """A table-top scene (:func:`kipode.data.scenes.sample_table_scene`): ``(poses, occluders)`` as
    :func:`_sample_scene` returns them. The dataset's own objects occlude each other; primitive
    occluders go in front of them and procedural distractors stand around them."""
    n_obj = len(objects)
    lo, hi = objects_per_image
    k = int(rng.integers(lo, min(hi, n_obj) + 1))
    chosen = rng.choice(n_obj, size=k, replace=False)
    pool = _distractor_objects()
    clutter = [pool[int(rng.integers(len(pool)))].mesh
               for _ in range(int(rng.integers(distractors[0], distractors[1] + 1)))]
    placed, others = sample_table_scene(rng, [objects[j].mesh for j in chosen], clutter, capture)
    poses = [(int(j), R, t) for j, (R, t) in zip(chosen, placed)]
    occ = _primitive_occluders(rng, objects, poses, occluders)
    occ += [(m, R, t) for m, (R, t) in zip(clutter, others)]
    return poses, occ


def _sample_scene(rng, objects, K, width, height, objects_per_image, occluders, size_px, distance=None,
                  distractors=(0, 0)):
    n_obj = len(objects)
    lo, hi = objects_per_image
    k = int(rng.integers(lo, min(hi, n_obj) + 1))
    chosen = rng.choice(n_obj, size=k, replace=False)
    f = 0.5 * (K[0, 0] + K[1, 1])
    poses, placed = [], []
    for j in chosen:
        o = objects[j]
        radius = o.models_info["diameter"] / 2000.0
        for _ in range(20):  # keep objects from interpenetrating
            # by apparent size, or (distance given) at a distance like the target data's, metres
            z = f * 2 * radius / rng.uniform(*size_px) if distance is None else rng.uniform(*distance)
            u = rng.uniform(0.1, 0.9) * width
            v = rng.uniform(0.1, 0.9) * height
            t = np.linalg.inv(K) @ np.array([u, v, 1.0]) * z
            if all(np.linalg.norm(t - t2) > 0.8 * (radius + r2) for t2, r2 in placed):
                break
        placed.append((t, radius))
        poses.append((int(j), random_rotation(rng), t))
    occ = _primitive_occluders(rng, objects, poses, occluders)
    if distractors[1] > 0:  # only then: the draws of datasets without distractors stay as they were
        zs = [t[2] for _, _, t in poses]
        for _ in range(int(rng.integers(distractors[0], distractors[1] + 1))):
            clutter = _distractor_objects()[int(rng.integers(len(OBJECT_NAMES)))]
            z = rng.uniform(min(zs) * 0.8, max(zs) * 1.6)  # around and behind the annotated objects
            uv = np.array([rng.uniform(-0.1, 1.1) * width, rng.uniform(-0.1, 1.1) * height, 1.0])
            occ.append((clutter.mesh, random_rotation(rng), np.linalg.inv(K) @ uv * z))
    return poses, occ


def _make_image(g: int, seed: int, objects, K, width, height, objects_per_image, occluders, size_px,
                distance=None, background="simple", distractors=(0, 0), *, layout: str = "free",
                capture: TableCapture | None = None, free_fraction: float = 0.0):
    rng = np.random.default_rng([seed, g])
    # The table layout draws its share of free images first; the free layout's draws stay as they were.
    if layout == "table" and rng.random() >= free_fraction:
        poses, occ = _sample_table(rng, objects, objects_per_image, occluders, distractors, capture)
    else:
        poses, occ = _sample_scene(rng, objects, K, width, height, objects_per_image, occluders, size_px,
                                   distance, distractors)
    background = BACKGROUNDS[background](rng, width, height)
    meshes = [objects[j].mesh for j, _, _ in poses] + [m for m, _, _ in occ]
    Rs = [R for _, R, _ in poses] + [R for _, R, _ in occ]
    ts = [t for _, _, t in poses] + [t for _, _, t in occ]
    out = render_scene(meshes, Rs, ts, K, width, height, background=background,
                       light=random_light(rng), ambient=float(rng.uniform(0.2, 0.55)))
    return poses, out


class _ImageJob(NamedTuple):
    """What every image of a split shares (sent once to each worker process)."""

    objects: list
    K: np.ndarray
    width: int
    height: int
    objects_per_image: tuple[int, int]
    occluders: tuple[int, int]
    size_px: tuple[float, float]
    seed: int
    image_format: str
    write_depth: bool
    distance: tuple[float, float] | None = None
    background: str = "simple"
    distractors: tuple[int, int] = (0, 0)
    layout: str = "free"
    capture: TableCapture | None = None
    free_fraction: float = 0.0


def write_annotated_image(scene: Path, im_id: int, objects, poses, out, K, *, image_format: str = "jpg",
                          write_depth: bool = False) -> tuple[list, list]:
    """Write one rendered image's files into a BOP scene folder; return its JSON entries.

    Writes ``mask/`` and ``mask_visib/`` ``{im_id:06d}_{gt_idx:06d}.png`` per annotated object, the
    depth (with ``write_depth``; :data:`DEPTH_SCALE` mm per unit) and, last, the rgb file: an image
    counts as written once its rgb file and annotations exist.

    Args:
        scene: the scene folder (its ``rgb/``, ``mask/``, ``mask_visib/`` (and ``depth/``) exist).
        im_id: the image's id in the scene.
        objects: the ``ObjectModel`` list the poses index.
        poses: ``[(j, cam_R_obj (3, 3), cam_t_obj (3,) metres)]``, the annotated objects in the order
            of ``out``'s masks (``objects[j]`` is the object).
        out: the :func:`kipode.rendering.render_scene` result (``rgb``, ``masks``, ``masks_visib``,
            ``depth``).
        K: ``(3, 3)`` intrinsics of the image.
        image_format: ``"jpg"`` or ``"png"``.
        write_depth: also write ``depth/{im_id:06d}.png``.

    Returns:
        ``(scene_gt entries, scene_gt_info entries)`` (``cam_R_m2c`` row-major, ``cam_t_m2c`` mm).
    """
    scene = Path(scene)
    gt, gt_info = [], []
    for gt_idx, (j, R, t) in enumerate(poses):
        o = objects[j]
        full, visib = out.masks[gt_idx], out.masks_visib[gt_idx]
        n_all, n_visib = int(full.sum()), int(visib.sum())
        gt.append({"cam_R_m2c": [float(x) for x in R.reshape(-1)],
                   "cam_t_m2c": [float(x) for x in t * 1000.0], "obj_id": int(o.obj_id)})
        gt_info.append({"bbox_obj": _bbox_of_projection(o.mesh, R, t, K),
                        "bbox_visib": bbox_of_mask(visib),
                        "px_count_all": n_all, "px_count_valid": n_all, "px_count_visib": n_visib,
                        "visib_fract": float(n_visib / n_all) if n_all > 0 else 0.0})
        name = f"{im_id:06d}_{gt_idx:06d}.png"
        write_image(scene / "mask" / name, full.astype(np.uint8) * 255)
        write_image(scene / "mask_visib" / name, visib.astype(np.uint8) * 255)
    if write_depth:
        d_units = np.round(out.depth * 1000.0 / DEPTH_SCALE)
        write_image(scene / "depth" / f"{im_id:06d}.png", np.clip(d_units, 0, 65535).astype(np.uint16))
    # The rgb file goes last: an image counts as written once its rgb file and annotations exist.
    write_image(scene / "rgb" / f"{im_id:06d}.{image_format}", out.rgb)
    return gt, gt_info


def _write_one_image(job: _ImageJob, g: int, scene: Path, im_id: int) -> tuple[int, list, list]:
    """Render image ``g`` and write its rgb, masks (and depth) files into ``scene``.

    Returns:
        ``(im_id, scene_gt entries, scene_gt_info entries)`` for the scene's JSON files.
    """
    poses, out = _make_image(g, job.seed, job.objects, job.K, job.width, job.height, job.objects_per_image,
                             job.occluders, job.size_px, job.distance, job.background, job.distractors,
                             layout=job.layout, capture=job.capture, free_fraction=job.free_fraction)
    gt, gt_info = write_annotated_image(scene, im_id, job.objects, poses, out, job.K,
                                        image_format=job.image_format, write_depth=job.write_depth)
    return im_id, gt, gt_info


_WORKER_JOB: _ImageJob | None = None


def _init_worker(job: _ImageJob) -> None:
    global _WORKER_JOB
    _WORKER_JOB = job
    cv2.setNumThreads(1)  # one image per process; the processes are the parallelism


def _worker_write(task: tuple[int, str, int]) -> tuple[int, list, list]:
    g, scene, im_id = task
    return _write_one_image(_WORKER_JOB, g, Path(scene), im_id)


@contextmanager
def _image_writer(job: _ImageJob, workers: int):
    """A function ``tasks -> iterator of results`` in task order: in this process when ``workers``
    is 1 or a call has fewer than :data:`POOL_MIN_IMAGES` tasks, else on a pool of ``workers``
    processes (each image is independent), started on first use and shut down on exit."""
    pool = None

    def write(tasks):
        nonlocal pool
        if workers <= 1 or len(tasks) < POOL_MIN_IMAGES:
            return (_write_one_image(job, g, Path(scene), im_id) for g, scene, im_id in tasks)
        if pool is None:
            # spawn, not fork: a forked child of a process that has used torch's or OpenCV's thread
            # pools can deadlock in them (it did, in cv2.setNumThreads). Each worker imports kipode's
            # renderer afresh, a few seconds, which is why small writes stay in this process.
            ctx = multiprocessing.get_context("spawn")
            pool = ctx.Pool(workers, initializer=_init_worker, initargs=(job,))
        return pool.imap(_worker_write, tasks, chunksize=2)

    try:
        yield write
    finally:
        if pool is not None:
            pool.terminate()  # every result has been consumed, or an error is on its way up
            pool.join()


def _settings(objects, split, seed, width, height, K, objects_per_image, occluders, size_px, image_format,
              images_per_scene, write_depth, distance=None, background="simple", distractors=(0, 0),
              layout="free", capture=None, free_fraction=0.0):
    out = {"split": split, "seed": int(seed), "width": int(width), "height": int(height),
           "cam_K": [float(x) for x in np.asarray(K).reshape(-1)],
           "objects": {str(o.obj_id): o.name for o in objects},
           "objects_per_image": list(objects_per_image), "occluders": list(occluders),
           "size_px": [float(s) for s in size_px], "image_format": image_format,
           "images_per_scene": int(images_per_scene), "write_depth": bool(write_depth)}
    # Only when used: the settings (and so the resumability) of earlier datasets stay as they were.
    if distance is not None:
        out["distance"] = [float(d) for d in distance]
    if background != "simple":
        out["background"] = background
    if distractors[1] > 0:
        out["distractors"] = [int(d) for d in distractors]
    if layout != "free":
        out["layout"] = layout
        out["capture"] = {k: list(v) if isinstance(v, tuple) else v
                          for k, v in dataclasses.asdict(capture).items()}
        out["free_fraction"] = float(free_fraction)
    return out


def _dir_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def write_dataset(root, objects: list[ObjectModel] | None = None, *, split: str = "train",
                  n_images: int = 1000, seed: int = 0, width: int = 640, height: int = 480, K=None,
                  objects_per_image: tuple[int, int] = (1, 3), occluders: tuple[int, int] = (0, 2),
                  size_px: tuple[float, float] = (100.0, 250.0), distance: tuple[float, float] | None = None,
                  background: str = "simple", distractors: tuple[int, int] = (0, 0),
                  layout: str = "free", capture: TableCapture | None = None, free_fraction: float = 0.0,
                  image_format: str = "jpg",
                  images_per_scene: int = 1000, write_depth: bool = False, flush_every: int = 50,
                  progress: bool = True, workers: int = 1) -> dict:
    """Render a synthetic BOP dataset (resumable, reproducible from ``seed``).

    Args:
        root: the dataset folder (created if needed).
        objects: the objects to show (default: :func:`kipode.objects.default_objects`).
        split: split folder name, e.g. ``"train"`` or ``"test"``. Use different seeds for
            different splits.
        n_images: total number of images of the split (a resume may raise it to add images).
        seed: the seed everything is drawn from.
        width, height: image size in pixels.
        K: ``(3, 3)`` intrinsics; default YCB-V's (:data:`YCBV_K`), which fits 640 x 480.
        objects_per_image: inclusive range of annotated objects per image (each at most once).
        occluders: inclusive range of unannotated occluders per image.
        size_px: range of the objects' apparent size (diameter in pixels) they are placed at.
        distance: instead of ``size_px``, place the objects at depths uniform in this range, metres
            (LM-O's objects lie 0.35 to 1.5 m from the camera).
        background: ``"simple"`` (:func:`random_background`), ``"clutter"``
            (:func:`clutter_background`, busier, closer to real scenes) or ``"photo"``
            (:func:`photo_clutter_background`: real photographs that scikit-image ships).
        distractors: inclusive range of unannotated clutter objects per image (kipode's procedural
            objects, around and behind the annotated ones; on the table with ``layout="table"``).
        layout: ``"free"``: objects at uniformly random rotations anywhere in the frame;
            ``"table"``: objects standing upright on a table, the dataset's own objects occluding
            each other, seen from a hand-held camera (:mod:`kipode.data.scenes`).
        capture: with ``layout="table"``, the ranges of the scene and camera
            (:class:`kipode.data.scenes.TableCapture`; default: its defaults).
        free_fraction: with ``layout="table"``, the share of images drawn with the free layout
            (uniform rotations), so that no pose of the rotation group is left unseen.
        image_format: ``"jpg"`` (quality 95, small) or ``"png"`` (lossless).
        images_per_scene: images per scene folder (BOP's scenes hold up to 1000).
        write_depth: also write ``depth/`` (uint16 png, :data:`DEPTH_SCALE` mm per unit).
        flush_every: rewrite the JSON files (atomically) after this many new images.
        progress: show a tqdm progress bar and print a summary.
        workers: processes rendering in parallel (1: this process); about linear up to the
            number of cores, once the workers have started (a few seconds; scenes with fewer than
            :data:`POOL_MIN_IMAGES` images to write stay in this process). Every image is drawn
            from its own seed, so the files are the same for any number of workers. The workers
            are started with ``spawn``, so a script that passes ``workers > 1`` needs the usual
            ``if __name__ == "__main__":`` guard.

    Returns:
        dict with ``root``, ``split``, ``n_images``, ``n_written`` (this call), ``n_instances``,
        ``bytes`` (size of the split folder), ``seconds`` and ``images_per_second`` (this call).
    """
    t_start = time.perf_counter()
    root = Path(root)
    objects = dataset_objects(objects)
    if not isinstance(n_images, int | np.integer) or n_images < 0:
        raise ValueError(f"n_images: must be a non-negative int, got {n_images!r}")
    if image_format not in ("jpg", "png"):
        raise ValueError(f"image_format: must be 'jpg' or 'png', got {image_format!r}")
    lo, hi = objects_per_image
    if not 1 <= lo <= hi:
        raise ValueError(f"objects_per_image: need 1 <= low <= high, got {objects_per_image!r}")
    if not 0 <= occluders[0] <= occluders[1]:
        raise ValueError(f"occluders: need 0 <= low <= high, got {occluders!r}")
    if not 0 < size_px[0] <= size_px[1]:
        raise ValueError(f"size_px: need 0 < low <= high, got {size_px!r}")
    if distance is not None and not (len(distance) == 2 and 0 < distance[0] <= distance[1]):
        raise ValueError(f"distance: need 0 < near <= far (metres), got {distance!r}")
    if background not in BACKGROUNDS:
        raise ValueError(f"background: must be one of {sorted(BACKGROUNDS)}, got {background!r}")
    if not 0 <= distractors[0] <= distractors[1]:
        raise ValueError(f"distractors: need 0 <= low <= high, got {distractors!r}")
    if layout not in LAYOUTS:
        raise ValueError(f"layout: must be one of {list(LAYOUTS)}, got {layout!r}")
    if layout == "table":
        capture = TableCapture() if capture is None else capture
        if not isinstance(capture, TableCapture):
            raise ValueError(f"capture: must be a kipode.data.scenes.TableCapture, got "
                             f"{type(capture).__name__}")
    elif capture is not None or free_fraction:
        raise ValueError("capture, free_fraction: only for layout='table'")
    if not 0.0 <= free_fraction <= 1.0:
        raise ValueError(f"free_fraction: must be in [0, 1], got {free_fraction!r}")
    if images_per_scene < 1:
        raise ValueError(f"images_per_scene: must be positive, got {images_per_scene!r}")
    if not is_positive_int(workers):
        raise ValueError(f"workers: must be a positive int, got {workers!r}")
    K = YCBV_K if K is None else np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.allclose(K[2], [0, 0, 1]):
        raise ValueError(f"K: must be a (3, 3) pinhole matrix with last row (0, 0, 1), got {K.tolist()}")

    settings = _settings(objects, split, seed, width, height, K, objects_per_image, occluders, size_px,
                         image_format, images_per_scene, write_depth, distance, background, distractors,
                         layout, capture, free_fraction)
    settings_path = root / split / _SETTINGS_FILE
    if settings_path.exists():
        old = read_json(settings_path)
        if old != settings:
            diff = sorted(k for k in set(old) | set(settings) if old.get(k) != settings.get(k))
            raise ValueError(f"{settings_path}: {root / split} holds a dataset made with other settings "
                             f"(differing: {diff}); choose another root or split, or delete it")
    (root / split).mkdir(parents=True, exist_ok=True)
    write_models(root, objects)
    camera = {"cx": float(K[0, 2]), "cy": float(K[1, 2]), "depth_scale": DEPTH_SCALE, "fx": float(K[0, 0]),
              "fy": float(K[1, 1]), "height": int(height), "width": int(width)}
    write_json_atomic(root / "camera.json", camera)
    write_json_atomic(settings_path, settings)

    n_written, n_instances = 0, 0
    bar = tqdm(total=int(n_images), desc=f"{root.name}/{split}", disable=not progress, unit="img")
    n_scenes = (int(n_images) + images_per_scene - 1) // images_per_scene
    job = _ImageJob(objects, K, width, height, objects_per_image, occluders, size_px, seed, image_format,
                    write_depth, None if distance is None else (float(distance[0]), float(distance[1])),
                    background, (int(distractors[0]), int(distractors[1])), layout, capture,
                    float(free_fraction))
    with _image_writer(job, workers) as write_images:
        for scene_id in range(n_scenes):
            scene = root / split / f"{scene_id:06d}"
            for sub in ("rgb", "mask", "mask_visib") + (("depth",) if write_depth else ()):
                (scene / sub).mkdir(parents=True, exist_ok=True)
            files = {name: scene / f"{name}.json" for name in ("scene_gt", "scene_camera", "scene_gt_info")}
            data = {name: (read_json(p) if p.exists() else {}) for name, p in files.items()}
            for name, d in data.items():
                if not isinstance(d, dict):
                    raise ValueError(f"{files[name]}: expected a JSON object keyed by image id")
            todo = []
            for im_id in range(min(images_per_scene, int(n_images) - scene_id * images_per_scene)):
                key = str(im_id)
                rgb_path = scene / "rgb" / f"{im_id:06d}.{image_format}"
                if all(key in d for d in data.values()) and rgb_path.exists():
                    n_instances += len(data["scene_gt"][key])
                    bar.update(1)
                else:
                    todo.append((scene_id * images_per_scene + im_id, str(scene), im_id))
            pending = 0
            for im_id, gt, gt_info in write_images(todo):
                key = str(im_id)
                data["scene_gt"][key] = gt
                data["scene_gt_info"][key] = gt_info
                data["scene_camera"][key] = {"cam_K": [float(x) for x in K.reshape(-1)],
                                             "depth_scale": DEPTH_SCALE}
                n_written += 1
                n_instances += len(gt)
                pending += 1
                bar.update(1)
                if pending >= flush_every:
                    _flush(files, data)
                    pending = 0
            _flush(files, data)
    bar.close()
    seconds = time.perf_counter() - t_start
    size = _dir_bytes(root / split)
    info = {"root": str(root), "split": split, "n_images": int(n_images), "n_written": n_written,
            "n_instances": n_instances, "bytes": size, "seconds": seconds,
            "images_per_second": n_written / max(seconds, 1e-9)}
    if progress:
        print(f"{root / split}: {n_images} images ({n_written} new), {n_instances} object instances, "
              f"{size / 1e6:.1f} MB, {seconds:.1f} s ({info['images_per_second']:.2f} images/s)")
    return info


def _flush(files: dict, data: dict) -> None:
    # Sort keys numerically so the files read like bop_toolkit's.
    for name, path in files.items():
        d = data[name]
        write_json_atomic(path, {k: d[k] for k in sorted(d, key=int)})
