"""``python -m kipode render``: write a synthetic BOP dataset (:func:`kipode.data.synthetic.write_dataset`).
"""

from __future__ import annotations

import argparse

__all__ = ["add_parser", "run"]


def add_parser(sub) -> None:
    from kipode.data.synthetic import default_render_workers
    from kipode.objects import OBJECT_NAMES

    p = sub.add_parser("render", help="write a synthetic BOP dataset of the procedural objects",
                       description="Render images of kipode's procedural objects with BOP annotations "
                                   "(scene_gt, scene_camera, scene_gt_info, models) into OUT/SPLIT. "
                                   "Resumable: run it again to finish an interrupted split or to add "
                                   "images (a larger --images).")
    p.add_argument("--out", required=True, help="dataset root folder")
    p.add_argument("--split", default="train", help="split folder name (default: %(default)s)")
    p.add_argument("--images", type=int, default=100, help="images in the split (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0,
                   help="the seed of the split; use different seeds for different splits "
                        "(default: %(default)s)")
    p.add_argument("--objects", nargs="+", default=None, choices=OBJECT_NAMES, metavar="NAME",
                   help=f"objects to show, of {', '.join(OBJECT_NAMES)} (default: all)")
    p.add_argument("--objects-per-image", type=int, nargs=2, default=(1, 3), metavar=("MIN", "MAX"),
                   help="annotated objects per image, inclusive range (default: 1 3)")
    p.add_argument("--format", dest="image_format", choices=["jpg", "png"], default="jpg",
                   help="image format (default: %(default)s)")
    p.add_argument("--depth", dest="write_depth", action="store_true", help="also write depth/ images")
    p.add_argument("--workers", type=int, default=default_render_workers(),
                   help="processes rendering in parallel (default: the CPU count, at most 8: %(default)s)")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from kipode.data.synthetic import write_dataset
    from kipode.objects import default_objects, make_object

    objects = [make_object(n) for n in args.objects] if args.objects else default_objects()
    lo, hi = args.objects_per_image  # write_dataset checks 1 <= MIN <= MAX; it would cap MAX silently
    if hi > len(objects):
        raise ValueError(f"objects-per-image: MAX {hi} exceeds the {len(objects)} objects chosen "
                         "(each appears at most once per image)")
    info = write_dataset(args.out, objects, split=args.split, n_images=args.images, seed=args.seed,
                         objects_per_image=(lo, hi), image_format=args.image_format,
                         write_depth=args.write_depth, progress=args.progress, workers=args.workers)
    if not args.progress:  # with the bar, write_dataset prints this summary itself
        print(f"{info['root']}/{info['split']}: {info['n_images']} images ({info['n_written']} new), "
              f"{info['n_instances']} object instances, {info['bytes'] / 1e6:.1f} MB")
    return 0
