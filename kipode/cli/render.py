"""``python -m kipode render``: write a synthetic BOP dataset (:func:`kipode.data.synthetic.write_dataset`).

Of kipode's procedural objects by default, or of anyone's objects with ``--models DIR`` (a BOP
``models/`` folder: meshes in millimetres, ``models_info.json``), e.g. training data for LM-O:
``python -m kipode render --models ../shared/bop/lmo/models --camera ../shared/bop/lmo/camera.json
--distance 346 1500 --out runs/lmo_synth --images 6000``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["add_parser", "run"]


def add_parser(sub) -> None:
    from kipode.data.synthetic import default_render_workers
    from kipode.objects import OBJECT_NAMES

    p = sub.add_parser("render", help="write a synthetic BOP dataset (procedural objects, or --models)",
                       description="Render images of kipode's procedural objects, or of a BOP models "
                                   "folder's objects (--models), with BOP annotations (scene_gt, "
                                   "scene_camera, "
                                   "scene_gt_info, masks, models) into OUT/SPLIT: random backgrounds, "
                                   "lighting and occluders. Resumable: run it again to finish an "
                                   "interrupted split or to add images (a larger --images).")
    p.add_argument("--out", required=True, help="dataset root folder")
    p.add_argument("--split", default="train", help="split folder name (default: %(default)s)")
    p.add_argument("--images", type=int, default=100, help="images in the split (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0,
                   help="the seed of the split; use different seeds for different splits "
                        "(default: %(default)s)")
    p.add_argument("--models", default=None, metavar="DIR",
                   help="a BOP models folder (obj_XXXXXX.ply in mm, models_info.json) whose objects to "
                        "render instead of the procedural ones")
    p.add_argument("--objects", nargs="+", default=None, metavar="NAME",
                   help=f"objects to show: names or obj_ids (procedural: {', '.join(OBJECT_NAMES)}; "
                        "default: all)")
    p.add_argument("--objects-per-image", type=int, nargs=2, default=(1, 3), metavar=("MIN", "MAX"),
                   help="annotated objects per image, inclusive range (default: 1 3)")
    p.add_argument("--occluders", type=int, nargs=2, default=(0, 2), metavar=("MIN", "MAX"),
                   help="unannotated occluding shapes per image, inclusive range (default: 0 2)")
    p.add_argument("--background", choices=["simple", "clutter"], default="simple",
                   help="simple: flat noise, gradients, shapes, stripes; clutter: busy desk-like scenes of "
                        "shapes and textures (default: %(default)s)")
    p.add_argument("--distractors", type=int, nargs=2, default=(0, 0), metavar=("MIN", "MAX"),
                   help="unannotated clutter objects (kipode's procedural ones) per image (default: 0 0)")
    p.add_argument("--camera", default=None, metavar="CAMERA_JSON",
                   help="a BOP camera.json (fx, fy, cx, cy, width, height) to render with "
                        "(default: YCB-V's intrinsics, 640 x 480)")
    p.add_argument("--distance", type=float, nargs=2, default=None, metavar=("NEAR_MM", "FAR_MM"),
                   help="place the objects at depths uniform in this range, millimetres (default: at "
                        "100-250 px apparent size)")
    p.add_argument("--format", dest="image_format", choices=["jpg", "png"], default="jpg",
                   help="image format (default: %(default)s)")
    p.add_argument("--depth", dest="write_depth", action="store_true", help="also write depth/ images")
    p.add_argument("--workers", type=int, default=default_render_workers(),
                   help="processes rendering in parallel (default: the CPU count, at most 8: %(default)s)")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")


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
    from kipode.data.bop_io import read_json

    cam = read_json(path)
    missing = [k for k in ("fx", "fy", "cx", "cy", "width", "height") if k not in cam]
    if missing:
        raise ValueError(f"{path}: missing {missing} (a BOP camera.json holds fx, fy, cx, cy, width, height)")
    K = [[float(cam["fx"]), 0.0, float(cam["cx"])],
         [0.0, float(cam["fy"]), float(cam["cy"])],
         [0.0, 0.0, 1.0]]
    return K, int(cam["width"]), int(cam["height"])


def run(args: argparse.Namespace) -> int:
    from kipode.data.synthetic import write_dataset
    from kipode.objects import default_objects, load_bop_objects

    if args.models is not None:
        if not Path(args.models).is_dir():
            raise FileNotFoundError(f"--models: {args.models} is not a folder (give a BOP models/ folder)")
        objects = load_bop_objects(args.models)
    else:
        objects = default_objects()
    objects = _choose(objects, args.objects)
    lo, hi = args.objects_per_image  # write_dataset checks 1 <= MIN <= MAX; it would cap MAX silently
    if hi > len(objects):
        raise ValueError(f"--objects-per-image: MAX {hi} exceeds the {len(objects)} objects chosen "
                         "(each appears at most once per image)")
    camera = {}
    if args.camera is not None:
        K, width, height = _camera(args.camera)
        camera = {"K": K, "width": width, "height": height}
    distance = None if args.distance is None else (args.distance[0] / 1000.0, args.distance[1] / 1000.0)
    info = write_dataset(args.out, objects, split=args.split, n_images=args.images, seed=args.seed,
                         objects_per_image=(lo, hi), occluders=tuple(args.occluders), distance=distance,
                         background=args.background, distractors=tuple(args.distractors),
                         image_format=args.image_format, write_depth=args.write_depth, progress=args.progress,
                         workers=args.workers, **camera)
    if not args.progress:  # with the bar, write_dataset prints this summary itself
        print(f"{info['root']}/{info['split']}: {info['n_images']} images ({info['n_written']} new), "
              f"{info['n_instances']} object instances, {info['bytes'] / 1e6:.1f} MB")
    return 0
