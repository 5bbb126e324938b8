"""What ``python -m kipode render`` writes: :class:`RenderConfig` and :func:`render_dataset`.

A :class:`RenderConfig` holds every setting of one synthetic BOP split (the command line's options
are built from its fields, :mod:`kipode._configs`); :func:`render_dataset` renders it with
:func:`kipode.data.synthetic.write_dataset`. Recipes build a config directly (``[[render]]``
tables), the command line from its arguments.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from kipode.data.bop_io import read_json
from kipode.data.scenes import TableCapture
from kipode.data.synthetic import default_render_workers, write_dataset
from kipode.objects import OBJECT_NAMES, default_objects, load_bop_objects

__all__ = ["RenderConfig", "render_dataset"]


@dataclass
class RenderConfig:
    """The settings of one rendered split.

    Attributes:
        out: dataset root folder
        split: split folder name
        images: images in the split
        seed: the seed of the split; use different seeds for different splits
        models: a BOP models folder (obj_XXXXXX.ply in mm, models_info.json) whose objects to render
            instead of the procedural ones
        objects: objects to show: names or obj_ids (default: all)
        objects_per_image: annotated objects per image, inclusive range (default: 1 3)
        occluders: unannotated occluding shapes per image, inclusive range (default: 0 2)
        background: simple: flat noise, gradients, shapes, stripes; clutter: busy desk-like scenes of
            shapes and textures; photo: real photographs (scikit-image's sample images)
        layout: free: objects at uniform rotations anywhere in the frame; table: objects standing
            upright on a table, occluding each other, seen by a hand-held camera
        free_fraction: with --layout table: the share of images drawn with the free layout
        elevation: with --layout table: camera elevation above the table, degrees (default: 0 89)
        in_front: with --layout table: annotated objects moved in front of another one, inclusive
            range (default: 0 2)
        distractors: unannotated clutter objects (kipode's procedural ones) per image (default: 0 0)
        camera: a BOP camera.json (fx, fy, cx, cy, width, height) to render with (default: YCB-V's
            intrinsics, 640 x 480)
        distance: place the objects at depths uniform in this range, millimetres (default: at
            100-250 px apparent size)
        image_format: image format
        write_depth: also write depth/ images
        workers: processes rendering in parallel (default: the CPU count, at most 8)
        progress: show a progress bar
    """

    out: str
    split: str = "train"
    images: int = 100
    seed: int = 0
    models: str | None = field(default=None, metadata={"metavar": "DIR"})
    objects: list[str] | None = field(default=None, metadata={"nargs": "+", "metavar": "NAME"})
    objects_per_image: tuple[int, int] = field(default=(1, 3),
                                               metadata={"nargs": 2, "metavar": ("MIN", "MAX")})
    occluders: tuple[int, int] = field(default=(0, 2), metadata={"nargs": 2, "metavar": ("MIN", "MAX")})
    background: str = field(default="simple", metadata={"choices": ["simple", "clutter", "photo"]})
    layout: str = field(default="free", metadata={"choices": ["free", "table"]})
    free_fraction: float = field(default=0.0, metadata={"metavar": "P"})
    elevation: tuple[float, float] = field(default=(0.0, 89.0),
                                           metadata={"nargs": 2, "metavar": ("LOW_DEG", "HIGH_DEG")})
    in_front: tuple[int, int] = field(default=(0, 2), metadata={"nargs": 2, "metavar": ("MIN", "MAX")})
    distractors: tuple[int, int] = field(default=(0, 0), metadata={"nargs": 2, "metavar": ("MIN", "MAX")})
    camera: str | None = field(default=None, metadata={"metavar": "CAMERA_JSON"})
    distance: tuple[float, float] | None = field(default=None,
                                                 metadata={"nargs": 2, "metavar": ("NEAR_MM", "FAR_MM")})
    image_format: str = field(default="jpg", metadata={"flag": "--format", "choices": ["jpg", "png"]})
    write_depth: bool = field(default=False, metadata={"flag": "--depth", "action": "store_true"})
    workers: int | None = None
    progress: bool = field(default=True, metadata={"flag": "--no-progress", "action": "store_false",
                                                   "help": "no progress bar"})


def _choose(objects, wanted):
    """The objects named (by name or obj_id) in ``wanted``; a clear error for an unknown one."""
    if not wanted:
        return objects
    by_key = {o.name: o for o in objects} | {str(o.obj_id): o for o in objects}
    unknown = [w for w in wanted if w not in by_key]
    if unknown:
        raise ValueError(f"--objects: unknown {unknown}; available: "
                         f"{', '.join(f'{o.name} ({o.obj_id})' for o in objects)}")
    return [by_key[w] for w in dict.fromkeys(wanted)]


def _camera(path) -> tuple[list, int, int]:
    """``(K, width, height)`` from a BOP ``camera.json``."""
    cam = read_json(path)
    missing = [k for k in ("fx", "fy", "cx", "cy", "width", "height") if k not in cam]
    if missing:
        raise ValueError(f"{path}: missing {missing} (a BOP camera.json holds fx, fy, cx, cy, width, height)")
    K = [[float(cam["fx"]), 0.0, float(cam["cx"])],
         [0.0, float(cam["fy"]), float(cam["cy"])],
         [0.0, 0.0, 1.0]]
    return K, int(cam["width"]), int(cam["height"])


def render_dataset(config: RenderConfig) -> dict:
    """Render the split ``config`` describes (resumable); returns :func:`write_dataset`'s summary."""
    if config.models is not None:
        if not Path(config.models).is_dir():
            raise FileNotFoundError(f"--models: {config.models} is not a folder (give a BOP models/ folder)")
        objects = load_bop_objects(config.models)
    else:
        objects = default_objects()
    objects = _choose(objects, config.objects)
    lo, hi = config.objects_per_image  # write_dataset checks 1 <= MIN <= MAX; it would cap MAX silently
    if hi > len(objects):
        raise ValueError(f"--objects-per-image: MAX {hi} exceeds the {len(objects)} objects chosen "
                         "(each appears at most once per image)")
    camera = {}
    if config.camera is not None:
        K, width, height = _camera(config.camera)
        camera = {"K": K, "width": width, "height": height}
    distance = None if config.distance is None else (config.distance[0] / 1000.0, config.distance[1] / 1000.0)
    table = {}
    # the capture's ranges; --distance is the camera's distance to the table scene
    if config.layout == "table":
        table = {"layout": "table", "free_fraction": config.free_fraction,
                 "capture": TableCapture(distance=distance or TableCapture().distance,
                                         elevation_deg=tuple(config.elevation),
                                         in_front=tuple(config.in_front))}
    workers = default_render_workers() if config.workers is None else config.workers
    return write_dataset(config.out, objects, split=config.split, n_images=config.images, seed=config.seed,
                         objects_per_image=(lo, hi), occluders=tuple(config.occluders), distance=distance,
                         background=config.background, distractors=tuple(config.distractors),
                         image_format=config.image_format, write_depth=config.write_depth,
                         progress=config.progress, workers=workers, **camera, **table)


#: The procedural objects' names, for the command line's help.
PROCEDURAL = OBJECT_NAMES
