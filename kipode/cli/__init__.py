"""The command line: ``python -m kipode <command> ...`` (also installed as ``kipode``).

Each subcommand is a module of this package with two functions: ``add_parser(subparsers)``
declares its options and ``run(args)`` runs it and returns the exit code; :data:`COMMANDS` lists
them in the order ``--help`` shows them. Commands:

* ``train``: train the keypoint U-Net (:mod:`kipode.train`), e.g.
  ``python -m kipode train --dataset synthetic --out runs/demo --epochs 2 --quick``, or every stage
  of a recipe (:mod:`kipode.recipes`): ``python -m kipode train --recipe quick --out runs/q``.
* ``evaluate``: the paper's meanLL protocol with calibration (:mod:`kipode.evaluate`), e.g.
  ``python -m kipode evaluate --seed 1 --images-per-object 20 --recursion 3 --json out.json``.
* ``render``: write a synthetic BOP dataset of the procedural objects
  (:func:`kipode.data.synthetic.write_dataset`, resumable), e.g.
  ``python -m kipode render --out data/kipode_synth --split test --images 100 --seed 3``.

Under ``torchrun --nproc_per_node=K -m kipode train|evaluate ...`` training runs data-parallel and
evaluation shards its cases (:mod:`kipode.distributed`); :func:`main` leaves the process group at the end.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from kipode import distributed

__all__ = ["main", "build_parser", "COMMANDS"]

#: The commands, in ``--help`` order; each is the module ``kipode.cli.<name>`` (imported when used,
#: so ``--help`` stays fast). Add new commands here.
COMMANDS: tuple[str, ...] = ("train", "evaluate", "render")


def _command(name: str):
    return importlib.import_module(f"kipode.cli.{name}")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``python -m kipode`` with every command of :data:`COMMANDS`."""
    parser = argparse.ArgumentParser(prog="python -m kipode",
                                     description="Ki-Pode: keypoint-based implicit pose distributions.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        _command(name).add_parser(sub)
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
    try:
        return int(_command(args.command).run(args) or 0)
    except (ValueError, FileNotFoundError) as err:
        print(f"python -m kipode {args.command}: error: {err}", file=sys.stderr)
        return 2
    finally:
        if "torch.distributed" in sys.modules:  # under torchrun: leave the process group
            distributed.shutdown()

