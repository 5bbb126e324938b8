"""``python -m kipode evaluate``: the paper's protocol on a model or the oracle (:mod:`kipode.evaluate`)."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from kipode.likelihood import parse_approx
from kipode.so3 import check_recursion

__all__ = ["add_parser", "add_arguments", "run"]


def add_parser(sub) -> None:
    p = sub.add_parser("evaluate", help="the paper's meanLL protocol, calibration and a per-object table",
                       description="Evaluate a model (the shipped one by default) on a fresh synthetic test "
                                   "set or a BOP split: meanLL per object beside the uniform -2.29 and the "
                                   "upper bound log(M / pi^2), spread, coverage of the 0.5 / 0.9 / 0.95 "
                                   "credible regions; --json writes the results.")
    add_arguments(p)


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``evaluate`` subcommand's options to ``parser``."""
    parser.add_argument("--checkpoint", default=None,
                        help="model checkpoint (default: the shipped model, data/models/default.pt)")
    parser.add_argument("--oracle", type=float, default=None, metavar="SIGMA_PX",
                        help="use Gaussian heatmaps of this width (pixels) around the true keypoints "
                             "instead of a model: an ideal-network reference and a smoke test")
    parser.add_argument("--oracle-symmetric", action="store_true",
                        help="with --oracle: mix each keypoint's Gaussian over the object's symmetries "
                             "(the clamp's half turn, the bowl's turns about its axis): a perfect network "
                             "that cannot tell the symmetric poses apart")
    parser.add_argument("--dataset", default="synthetic",
                        help="'synthetic' (a fresh test set made from --seed, cached in the user's "
                             "cache folder) or the root of a BOP dataset (default: %(default)s)")
    parser.add_argument("--split", default="test", help="BOP split to read (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the test set, the crops and the position noise (default: %(default)s)")
    parser.add_argument("--images-per-object", type=int, default=20,
                        help="test images per object (default: %(default)s)")
    parser.add_argument("--recursion", type=int, default=3,
                        help="HEALPix recursion of the rotation grid, coarse-to-fine above 3 "
                             "(default: %(default)s)")
    parser.add_argument("--approx", default="coupled",
                        help="'coupled' (Eq. 6), 'independent' (Eq. 4) or a number tau "
                             "(default: %(default)s)")
    parser.add_argument("--translation-steps", type=int, default=11,
                        help="translation grid points per image axis over 10 mm (default: %(default)s, "
                             "the paper's 11 x 11)")
    parser.add_argument("--json", default=None, metavar="OUT", help="write the results as JSON here")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    return parser


def _crop_dataset(records, keypoints, crop_size: int, seed: int):
    from kipode.data.crops import CropDataset

    return CropDataset(records, keypoints, crop_size=crop_size, augment=False, seed=seed,
                       position_noise=0.010)


def run(args: argparse.Namespace) -> int:
    """Run ``python -m kipode evaluate`` from parsed arguments; returns the exit status."""
    from kipode.checkpoint import check_objects_match, keypoints_from_meta, load_model
    from kipode.data.bop import BopDataset, dataset_objects
    from kipode.data.testset import synthetic_test_set
    from kipode.evaluate import evaluate_cases, make_cases
    from kipode.keypoints import object_keypoints
    from kipode.oracle import symmetry_mixtures

    progress = not args.no_progress
    approx = parse_approx(args.approx)
    check_recursion(args.recursion)
    if args.images_per_object < 1:
        raise ValueError(f"--images-per-object: must be positive, got {args.images_per_object}")
    if args.oracle is not None and args.checkpoint is not None:
        raise ValueError("--oracle, --checkpoint: give one of them (the oracle needs no model)")
    if args.oracle_symmetric and args.oracle is None:
        raise ValueError("--oracle-symmetric: needs --oracle SIGMA_PX (it shapes the oracle's heatmaps)")
    if args.oracle is not None and not args.oracle > 0:
        raise ValueError(f"--oracle: the Gaussians' width must be a positive number of pixels, "
                         f"got {args.oracle}")
    t0 = time.perf_counter()
    if args.dataset == "synthetic":
        root = synthetic_test_set(args.seed, args.images_per_object, progress=progress)
    else:
        root = Path(args.dataset)
        if not root.is_dir():
            raise FileNotFoundError(f"--dataset: {root} is not a folder (give 'synthetic' or a BOP root)")
    dataset = BopDataset(root, split=args.split)
    if not len(dataset):
        raise ValueError(f"--dataset: {root} ({args.split}) has no usable records")
    objects = dataset_objects(root, obj_ids=dataset.obj_ids)  # the dataset's own, never another's
    names = {o.obj_id: o.name for o in objects}
    if args.oracle is not None:
        model, meta = None, None
        keypoints = object_keypoints(objects)
        crop_size = 64
        source = f"{'symmetric ' if args.oracle_symmetric else ''}oracle heatmaps (sigma {args.oracle:g} px)"
    else:
        model, meta = load_model(args.checkpoint)
        check_objects_match(meta, names, where=args.checkpoint or "the shipped model")
        keypoints = keypoints_from_meta(meta)
        crop_size = int(meta.get("crop_size", 64))
        source = f"model {args.checkpoint or 'shipped default'}"
    t_data = time.perf_counter() - t0
    # Crop i is drawn from (seed, i) over the whole split, so an image's crop does not depend on
    # how many images are asked for; make_cases cuts only the first crops of each object.
    crops = _crop_dataset(list(dataset), keypoints, crop_size, args.seed)
    t1 = time.perf_counter()
    cases = make_cases(crops, keypoints, model=model, images_per_object=args.images_per_object,
                       oracle_sigma=args.oracle if args.oracle is not None else 1.0,
                       oracle_symmetries=symmetry_mixtures(objects) if args.oracle_symmetric else None,
                       names=names, symmetries={o.obj_id: o.symmetries() for o in objects},
                       progress=progress)
    t_heat = time.perf_counter() - t1
    result = evaluate_cases(cases, recursion=args.recursion, approx=approx, seed=args.seed,
                            translation_steps=args.translation_steps, progress=progress)
    print(f"kipode evaluate: {source} on {root} ({args.split}), seed {args.seed}")
    print(result.table())
    print(f"time: data {t_data:.1f} s, crops + heatmaps {t_heat:.1f} s, distributions {result.seconds:.1f} s "
          f"({1000 * result.seconds / len(cases):.0f} ms per image)")
    if args.json:
        out = Path(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result.to_json(), indent=2) + "\n")
        print(f"wrote {out}")
    return 0
