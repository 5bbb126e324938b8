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
from kipode._configs import add_arguments as add_config_arguments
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
    # One option per field of TrainConfig, its help the field's doc (kipode._configs).
    add_config_arguments(p, TrainConfig)
    p.add_argument("--recipe", default=None, metavar="PATH_OR_NAME",
                   help="run every stage of this recipe (a TOML file, or a name in recipes/: quick, default, "
                        "lmo) into OUT/<stage>, resumably; see kipode.recipes")
    # Keep this last: every default is marked, so that run() tells the options given from the rest.
    marked = {f: _Default(getattr(d, f) if p.get_default(f) is None else p.get_default(f))
              for f in d.__dataclass_fields__}
    p.set_defaults(recipe=_Default(None), **marked)


def _flag(name: str) -> str:
    """The command-line spelling of TrainConfig's field ``name`` (its metadata's ``flag``, else --name)."""
    meta = TrainConfig.__dataclass_fields__[name].metadata
    return meta.get("flag", "--" + name.replace("_", "-"))


def _run_recipe(args: argparse.Namespace, given: set[str], fields: set[str]) -> dict:
    if "quick" in given:
        raise ValueError("--quick, --recipe: give one of them (quick mode never shrinks a recipe; the quick "
                         "recipe is --recipe quick)")
    if "out" not in given:
        raise ValueError("--recipe: needs --out DIR (each stage trains in DIR/<stage>)")
    extra = sorted(k for k in given & fields if k not in (*RUN_OPTIONS, "out", "resume", "export", "half"))
    if extra:
        allowed = ", ".join(_flag(k) for k in RUN_OPTIONS)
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
