"""``python -m kipode evaluate``: the paper's protocol on a model or the oracle (:mod:`kipode.pipeline`).

The options are :class:`kipode.pipeline.EvalConfig`'s fields (one per field, its help the field's doc);
:func:`kipode.pipeline.run_evaluation` does the work, prints the tables and writes ``--json``.
"""

from __future__ import annotations

import argparse

from kipode._configs import add_arguments as add_config_arguments
from kipode._configs import from_args
from kipode.pipeline import EvalConfig, run_evaluation

__all__ = ["add_parser", "add_arguments", "run"]


def add_parser(sub) -> None:
    p = sub.add_parser("evaluate", help="the paper's meanLL protocol, calibration and a per-object table",
                       description="Evaluate a model (the shipped one by default) on a fresh synthetic test "
                                   "set or a BOP split: meanLL per object beside the uniform -2.29 and the "
                                   "upper bound log(M / pi^2), spread, coverage of the 0.5 / 0.9 / 0.95 "
                                   "credible regions; --json writes the results.")
    add_arguments(p)


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``evaluate`` subcommand's options to ``parser``: one per field of
    :class:`kipode.pipeline.EvalConfig`."""
    return add_config_arguments(parser, EvalConfig)


def run(args: argparse.Namespace) -> int:
    """Run ``python -m kipode evaluate`` from parsed arguments; returns the exit status."""
    run_evaluation(from_args(EvalConfig, args))
    return 0
