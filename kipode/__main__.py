"""The command line: ``python -m kipode <command> ...`` (also installed as ``kipode``).

Each subcommand is a pair of small functions: ``_add_<name>(subparsers)`` declares its options
and ``_run_<name>(args)`` runs it and returns the exit code; :data:`COMMANDS` lists the pairs
in the order ``--help`` shows them. Commands:

* ``train``: train the keypoint U-Net (:mod:`kipode.train`), e.g.
  ``python -m kipode train --dataset synthetic --out runs/demo --epochs 2 --quick``.
* ``evaluate``: the paper's meanLL protocol with calibration (:mod:`kipode.evaluate`), e.g.
  ``python -m kipode evaluate --seed 1 --images-per-object 20 --recursion 3 --json out.json``.
* ``render``: write a synthetic BOP dataset of the procedural objects
  (:func:`kipode.data.synthetic.write_dataset`, resumable), e.g.
  ``python -m kipode render --out data/kipode_synth --split test --images 100 --seed 3``.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

__all__ = ["main", "build_parser", "COMMANDS"]


def _add_train(sub) -> None:
    from kipode.train import TrainConfig

    d = TrainConfig()
    p = sub.add_parser("train", help="train the keypoint U-Net on a BOP dataset (synthetic by default)",
                       description="Train the ResNet-18 U-Net of Ki-Pode (Eq. 7 loss) with periodic meanLL "
                                   "validation, atomic checkpoints in --out and --resume.")
    p.add_argument("--dataset", default=d.dataset,
                   help="'synthetic' (kipode's procedural objects, written under OUT/synthetic) or a BOP "
                        "dataset root (default: %(default)s)")
    p.add_argument("--out", default=d.out, help="output folder (default: %(default)s)")
    p.add_argument("--epochs", type=int, default=d.epochs, help="default: %(default)s")
    p.add_argument("--batch-size", type=int, default=d.batch_size, help="default: %(default)s")
    p.add_argument("--crop-size", type=int, default=d.crop_size,
                   help="crop side in pixels, a multiple of 32 (default: %(default)s)")
    p.add_argument("--width", type=float, default=d.width,
                   help="channel multiplier of the U-Net; 1 is the paper's ResNet-18 (default: %(default)s)")
    p.add_argument("--lr", type=float, default=d.lr, help="peak AdamW learning rate (default: %(default)s)")
    p.add_argument("--weight-decay", type=float, default=d.weight_decay, help="default: %(default)s")
    p.add_argument("--seed", type=int, default=d.seed, help="default: %(default)s")
    p.add_argument("--device", default=d.device, help="cpu, cuda or mps (default: %(default)s)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt when it exists")
    p.add_argument("--quick", action="store_true",
                   help="a handful of steps on a tiny set, in seconds "
                        "(also on with KIPODE_QUICK=1 or CI=true)")
    p.add_argument("--objects", nargs="+", default=None,
                   help="procedural objects for --dataset synthetic (default: all)")
    p.add_argument("--images-per-object", type=int, default=d.images_per_object,
                   help="synthetic training images per object (default: %(default)s)")
    p.add_argument("--val-images-per-object", type=int, default=d.val_images_per_object,
                   help="validation crops per object (default: %(default)s)")
    p.add_argument("--val-every", type=int, default=d.val_every,
                   help="validate every N steps, 0 for epoch ends only (default: %(default)s)")
    p.add_argument("--val-recursion", type=int, default=d.val_recursion,
                   help="HEALPix recursion of the validation grid (default: %(default)s)")
    p.add_argument("--checkpoint-minutes", type=float, default=d.checkpoint_minutes,
                   help="write OUT/last.pt at least this often (default: %(default)s)")
    p.add_argument("--log-every", type=int, default=d.log_every, help="default: %(default)s")
    p.add_argument("--max-steps", type=int, default=None, help="stop after this many steps in all")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    p.add_argument("--workers", type=int, default=d.workers,
                   help="DataLoader worker processes; 0 keeps --resume exact (default: %(default)s)")
    p.add_argument("--no-augment", dest="augment", action="store_false", help="turn augmentations off")
    p.add_argument("--sigma", type=float, default=d.sigma,
                   help="target Gaussian std in pixels (default: %(default)s, the paper's; the shipped "
                        "model's last two stages used 0.25, see data/models/README.md)")
    p.add_argument("--pretrained", default=None,
                   help="local torchvision resnet18 state_dict (.pth) for the encoder; width 1 only")
    p.add_argument("--init", default=None,
                   help="start from the weights of this kipode model.pt (fine-tuning; the optimizer "
                        "and learning-rate schedule start afresh)")
    p.add_argument("--cache-gb", type=float, default=d.cache_gb,
                   help="GB of decoded training images kept in memory (default: %(default)s)")
    p.add_argument("--export", default=None,
                   help="also copy the final model to this .pt path, with its curve and history beside it")
    p.add_argument("--half", action="store_true", help="store the exported model in float16")
    p.add_argument("--precision", choices=["auto", "fp32", "bf16"], default=d.precision,
                   help="auto: float16 autocast on CUDA, float32 elsewhere; bf16: bfloat16 autocast "
                        "(about 2x faster on CPUs with AMX/AVX512-BF16); fp32: off (default: %(default)s)")
    p.add_argument("--train-split", default=d.train_split,
                   help="BOP split to train on (default: %(default)s)")
    p.add_argument("--val-split", default=d.val_split,
                   help="BOP split to validate on; missing: hold out 5%% of the training crops "
                        "(default: %(default)s)")


def _run_train(args: argparse.Namespace) -> int:
    from kipode.train import TrainConfig, train

    fields = set(TrainConfig.__dataclass_fields__)
    config = TrainConfig(**{k: v for k, v in vars(args).items() if k in fields})
    result = train(config)
    line = f"model: {result['out']}/model.pt"
    if result.get("export"):
        line += f"  exported: {result['export']}"
    print(line)
    return 0


def _add_evaluate(sub) -> None:
    from kipode.evaluate import add_cli_arguments

    p = sub.add_parser("evaluate", help="the paper's meanLL protocol, calibration and a per-object table",
                       description="Evaluate a model (the shipped one by default) on a fresh synthetic test "
                                   "set or a BOP split: meanLL per object beside the uniform -2.29 and the "
                                   "upper bound log(M / pi^2), spread, coverage of the 0.5 / 0.9 / 0.95 "
                                   "credible regions; --json writes the results.")
    add_cli_arguments(p)


def _run_evaluate(args: argparse.Namespace) -> int:
    from kipode.evaluate import run_cli

    return run_cli(args)


def _add_render(sub) -> None:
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


def _run_render(args: argparse.Namespace) -> int:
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


# (name, add-parser function, run function), in --help order. Add new commands here.
COMMANDS: list[tuple[str, Callable, Callable[[argparse.Namespace], int]]] = [
    ("train", _add_train, _run_train),
    ("evaluate", _add_evaluate, _run_evaluate),
    ("render", _add_render, _run_render),
]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``python -m kipode`` with every command of :data:`COMMANDS`."""
    parser = argparse.ArgumentParser(prog="python -m kipode",
                                     description="Ki-Pode: keypoint-based implicit pose distributions.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for _name, add, _run in COMMANDS:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv`` (default: ``sys.argv[1:]``), run the command, return its exit code.

    Bad option values (a ``ValueError`` or missing file) print one clear line and return 2.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    run = {name: run for name, _add, run in COMMANDS}[args.command]
    try:
        return int(run(args) or 0)
    except (ValueError, FileNotFoundError) as err:
        print(f"python -m kipode {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
