"""``python -m kipode train``: train the keypoint U-Net (:mod:`kipode.train`), or a recipe's stages.

Quick mode (``--quick``, ``KIPODE_QUICK=1``, ``CI=true``) gives every option the user did not give
its quick value (:func:`kipode.config.quick_config`); an option given always wins. ``--recipe
PATH_OR_NAME`` runs every stage of a recipe (:mod:`kipode.recipes`): beside it only the run's options
(:data:`kipode.recipes.RUN_OPTIONS`, ``--out``, ``--export``, ``--half``) may be given, and
``--quick`` is an error (the quick recipe is ``--recipe quick``).
"""

from __future__ import annotations

import argparse

from kipode import distributed
from kipode._env import quick_mode
from kipode.config import quick_config
from kipode.recipes import RUN_OPTIONS, run_recipe
from kipode.train import TrainConfig, train

__all__ = ["add_parser", "run"]


class _Default:
    """An option's default, kept apart from a value the user gave; shown as the value in ``--help``."""

    def __init__(self, value):
        self.value = value

    def __str__(self) -> str:
        return str(self.value)


def _given(args: argparse.Namespace) -> set[str]:
    """The options the user gave; the defaults in ``args`` become plain values again."""
    given = set()
    for key, value in vars(args).items():
        if isinstance(value, _Default):
            setattr(args, key, value.value)
        else:
            given.add(key)
    return given


def add_parser(sub) -> None:
    d = TrainConfig()
    p = sub.add_parser("train", help="train the keypoint U-Net on a BOP dataset (synthetic by default)",
                       description="Train the ResNet-18 U-Net of Ki-Pode (Eq. 7 loss) with periodic meanLL "
                                   "validation, atomic checkpoints in --out and --resume.")
    p.add_argument("--method", choices=["kipode", "ipdf"], default=d.method,
                   help="kipode: the keypoint U-Net (Eq. 7); ipdf: the IPDF baseline (kipode.baselines.ipdf) "
                        "on the same data, crops and augmentations (default: %(default)s)")
    p.add_argument("--dataset", default=d.dataset,
                   help="'synthetic' (kipode's procedural objects, written under OUT/synthetic) or a BOP "
                        "dataset root (default: %(default)s)")
    p.add_argument("--recipe", default=None, metavar="PATH_OR_NAME",
                   help="run every stage of this recipe (a TOML file, or a name in recipes/: quick, default, "
                        "lmo) into OUT/<stage>, resumably; see kipode.recipes")
    p.add_argument("--out", default=d.out, help="output folder (default: %(default)s)")
    p.add_argument("--epochs", type=int, default=d.epochs, help="default: %(default)s")
    p.add_argument("--batch-size", type=int, default=d.batch_size,
                   help="crops per step, over all processes: under torchrun each of K takes 1/K "
                        "(default: %(default)s)")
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
                   help="DataLoader worker processes reading the crops; the batches are the same for any "
                        "number, --resume included (default: %(default)s)")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bars")
    p.add_argument("--no-augment", dest="augment", action="store_false", help="turn augmentations off")
    p.add_argument("--sigma", type=float, default=d.sigma,
                   help="std of the target Gaussians in pixels; their blur stays in the heatmaps and so in "
                        "the pose distribution; 0: one-hot targets on the pixel nearest each keypoint, "
                        "clamped into the crop (default: %(default)s, the paper's)")
    p.add_argument("--pretrained", default=None,
                   help="local torchvision resnet18 state_dict (.pth) for the encoder; width 1 only")
    p.add_argument("--init", default=None,
                   help="start from the weights of this kipode model.pt (fine-tuning; the optimizer "
                        "and learning-rate schedule start afresh)")
    p.add_argument("--init-backbone", default=None,
                   help="start the encoder and decoder from this kipode model.pt, whatever its objects "
                        "(the per-object head starts afresh)")
    p.add_argument("--cache-gb", type=float, default=d.cache_gb,
                   help="GB of decoded training images kept in memory (default: %(default)s)")
    p.add_argument("--export", default=None,
                   help="also copy the final model to this .pt path, with its curve and history beside it")
    p.add_argument("--half", action="store_true", help="store the exported model in float16")
    p.add_argument("--precision", choices=["auto", "fp32", "bf16", "fp16"], default=d.precision,
                   help="auto: float16 autocast with a gradient scaler on CUDA, float32 elsewhere; fp16: the "
                        "same, CUDA only; bf16: bfloat16 autocast (about 2x faster on CPUs with "
                        "AMX/AVX512-BF16); fp32: off (default: %(default)s)")
    p.add_argument("--ipdf-hidden", type=int, default=d.ipdf_hidden,
                   help="--method ipdf: units per MLP layer (default: %(default)s, IPDF's)")
    p.add_argument("--ipdf-layers", type=int, default=d.ipdf_layers,
                   help="--method ipdf: hidden layers of the MLP (default: %(default)s)")
    p.add_argument("--ipdf-frequencies", type=int, default=d.ipdf_frequencies,
                   help="--method ipdf: frequencies of the positional encoding (default: %(default)s)")
    p.add_argument("--ipdf-queries-recursion", type=int, default=d.ipdf_queries_recursion,
                   help="--method ipdf: HEALPix level of each step's randomly turned query grid, "
                        "72 * 8**s rotations (default: %(default)s)")
    p.add_argument("--train-split", default=d.train_split,
                   help="BOP split to train on (default: %(default)s)")
    p.add_argument("--val-split", default=d.val_split,
                   help="BOP split to validate on; missing: hold out 5%% of the training crops "
                        "(default: %(default)s)")
    # Keep this last: every default is marked, so that run() tells the options given from the rest.
    marked = {f: _Default(getattr(d, f) if p.get_default(f) is None else p.get_default(f))
              for f in d.__dataclass_fields__}
    p.set_defaults(recipe=_Default(None), **marked)


def _flag(field: str) -> str:
    return {"augment": "--no-augment", "progress": "--no-progress"}.get(field, "--" + field.replace("_", "-"))


def _run_recipe(args: argparse.Namespace, given: set[str], fields: set[str]) -> dict:
    if "quick" in given:
        raise ValueError("--quick, --recipe: give one of them (quick mode never shrinks a recipe; the quick "
                         "recipe is --recipe quick)")
    if "out" not in given:
        raise ValueError("--recipe: needs --out DIR (each stage trains in DIR/<stage>)")
    extra = sorted(k for k in given & fields if k not in (*RUN_OPTIONS, "out", "resume", "export", "half"))
    if extra:
        allowed = ", ".join(_flag(k) for k in RUN_OPTIONS if k != "plot")
        raise ValueError(f"{', '.join(_flag(k) for k in extra)}: set by the recipe; beside --recipe only "
                         f"--out, --export, --half and {allowed} may be given (edit a copy of the recipe "
                         "for the rest)")
    overrides = {k: getattr(args, k) for k in given & set(RUN_OPTIONS)}
    return run_recipe(args.recipe, args.out, overrides=overrides, export=args.export, half=args.half)


def run(args: argparse.Namespace) -> int:
    import sys


    given = _given(args)
    fields = set(TrainConfig.__dataclass_fields__)
    if args.recipe is not None:
        result = _run_recipe(args, given, fields)
        line = f"model: {result['model']}"
    else:
        options = {k: v for k, v in vars(args).items() if k in fields}
        if args.quick or quick_mode():
            config = quick_config(**{k: options[k] for k in given & fields if k != "quick"})
            shown = ("epochs", "max_steps", "images_per_object", "batch_size", "crop_size", "width")
            taken = {k: getattr(config, k) for k in shown if k not in given}
            why = "--quick" if args.quick else "KIPODE_QUICK=1 or CI=true"
            print(f"quick mode ({why}): the options given win; the others take quick mode's values: "
                  + ", ".join(f"{k} {v}" for k, v in taken.items()), file=sys.stderr)
        else:
            config = TrainConfig(**options)
        result = train(config)
        line = f"model: {result['out']}/model.pt"
    if result.get("export"):
        line += f"  exported: {result['export']}"
    if distributed.context().main:
        print(line)
    return 0
