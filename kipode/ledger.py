"""The compute ledger: a model's whole training budget on its own machine and on one reference clock.

A run trained on AMX cores in bfloat16 and one trained on shared AVX2 cores in float32 cannot be set
side by side by their wall clocks. The reference clock (``data/models/reference_clock.json``, written
by ``benchmarks/bench_training_methods.py --json`` on quiet cores) holds the seconds of one training
step of each network, measured side by side on one machine; a run's hours on that clock are its steps
times its network's step. :func:`kipode.checkpoint.export_model` writes them into a shipped model's
``meta["budget"]``, and ``data/models/README.md``'s ledger table lists them.

The clock's rows are named by each method's ``clock_key`` (:class:`kipode.methods.PoseMethod`:
``"kipode"``, ``"ipdf/577"``, ...), so the ledger knows no method by name.

Example:
    >>> clock = {"step_seconds": {"kipode": 1.8, "ipdf/577": 0.3}}
    >>> reference_step_seconds("ipdf/577", {"width": 0.5, "crop_size": 64}, clock)
    0.3
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path

__all__ = ["REFERENCE_CLOCK_NAME", "reference_clock_path", "load_reference_clock", "reference_step_seconds",
           "ledger_row", "with_reference_seconds"]

#: The reference clock's file name, beside the shipped models.
REFERENCE_CLOCK_NAME = "reference_clock.json"


def reference_clock_path() -> Path:
    """The committed reference clock: ``data/models/reference_clock.json`` beside the shipped models
    (written by ``benchmarks/bench_training_methods.py --json`` on quiet cores)."""
    return Path(__file__).resolve().parents[1] / "data" / "models" / REFERENCE_CLOCK_NAME


def load_reference_clock(path: str | os.PathLike | None = None) -> dict:
    """The reference clock's JSON: ``{"step_seconds": {clock_key: seconds per step}, "cpu", "date", ...}``.

    Raises:
        FileNotFoundError: no file at ``path``, with the command that writes one.
        ValueError: the file is not JSON, or has no ``step_seconds`` table of positive numbers.
    """
    path = Path(path) if path is not None else reference_clock_path()
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no reference clock; write one on quiet cores with "
                                f"`.venv/bin/python benchmarks/bench_training_methods.py --json {path}`")
    try:
        clock = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from err
    table = clock.get("step_seconds") if isinstance(clock, dict) else None
    if not isinstance(table, dict) or not table or not all(
            isinstance(v, (int, float)) and v > 0 for v in table.values()):
        raise ValueError(f"{path}: needs a 'step_seconds' table of positive seconds per step, got {table!r}")
    return clock


def reference_step_seconds(key: str, meta: Mapping, clock: Mapping) -> float:
    """The reference clock's seconds per training step for a method's network.

    The clock times width 0.5, 64 px crops and batch 32 (the shipped setting); a checkpoint of another
    setting is refused rather than put on a clock that did not time it. Ki-Pode's heads (16 channels
    per object) differ between models of 5 and 8 objects by a 1 x 1 convolution, which the clock does
    not tell apart.

    Args:
        key: the method's ``clock_key`` (``"kipode"``, ``"ipdf/4609"``, ...).
        meta: a checkpoint's metadata, for its setting (``"width"``, ``"crop_size"``, ``args["batch_size"]``).
        clock: :func:`load_reference_clock`'s dict.

    Raises:
        ValueError: the setting differs from the clock's, or the clock has no row for ``key``.
    """
    args = meta.get("args") or {}
    setting = (float(meta.get("width", args.get("width", 0.5))),
               int(meta.get("crop_size", args.get("crop_size", 64))), int(args.get("batch_size", 32)))
    timed = (float(clock.get("width", 0.5)), int(clock.get("crop_size", 64)),
             int(clock.get("batch_size", 32)))
    if setting != timed:
        raise ValueError(f"meta: width, crop size and batch {setting} are not the reference clock's {timed}")
    table = clock["step_seconds"]
    if key not in table:
        raise ValueError(f"clock: no step time for {key!r}; it has {sorted(table)}")
    return float(table[key])


def ledger_row(budget: Mapping, key: str, meta: Mapping, clock: Mapping) -> dict:
    """One row of the compute ledger: a whole training budget on its own machine and on the reference clock.

    Args:
        budget: the budget's ``total`` (:func:`kipode.checkpoint.training_budget`: ``steps``,
            ``crops_seen``, ``images``, ``seconds``, ``precision``), over all stages.
        key: the method's ``clock_key``.
        meta: the checkpoint's metadata, for its setting (:func:`reference_step_seconds`).
        clock: :func:`load_reference_clock`'s dict.

    Returns:
        ``{"steps", "crops_seen", "images", "hours", "precision", "reference_step_seconds",
        "reference_hours"}``: ``hours`` on the machines that trained it, ``reference_hours`` its steps
        times the clock's seconds per step (float32 on the clock's machine).

    Example:
        >>> clock = {"step_seconds": {"kipode": 1.8}}
        >>> ledger_row({"steps": 2000, "seconds": 7200.0}, "kipode", {}, clock)["reference_hours"]
        1.0
    """
    step_s = reference_step_seconds(key, meta, clock)
    steps = int(budget["steps"])
    seconds = budget.get("seconds")
    return {"steps": steps, "crops_seen": budget.get("crops_seen"), "images": budget.get("images"),
            "hours": None if seconds is None else float(seconds) / 3600, "precision": budget.get("precision"),
            "reference_step_seconds": step_s, "reference_hours": steps * step_s / 3600}


def with_reference_seconds(budget: Mapping, key: str, meta: Mapping, clock: Mapping) -> dict:
    """``budget`` (:func:`kipode.checkpoint.training_budget`'s) with ``reference_seconds`` in its ``run`` and
    its ``total`` (steps times the clock's step for the method's ``key`` at the setting of ``meta``) and
    ``reference_clock``: the clock's key, date, CPU and seconds per step, so the file says which clock
    its figures are on.

    A ``total`` of ``None`` (the budget a run started from is unknown) stays ``None``.

    Example:
        >>> b = {"run": {"steps": 3600}, "total": {"steps": 7200}}
        >>> out = with_reference_seconds(b, "kipode", {}, {"step_seconds": {"kipode": 0.5}})
        >>> out["run"]["reference_seconds"], out["total"]["reference_seconds"]
        (1800.0, 3600.0)
    """
    step_s = reference_step_seconds(key, meta, clock)
    out = dict(budget)
    for part in ("run", "total"):
        if out.get(part) is not None:
            out[part] = dict(out[part], reference_seconds=int(out[part]["steps"]) * step_s)
    out["reference_clock"] = {"file": REFERENCE_CLOCK_NAME, "key": key, "date": clock.get("date"),
                              "cpu": (clock.get("cpu") or {}).get("model"), "step_seconds": step_s}
    return out
