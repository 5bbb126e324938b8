"""One clock for training runs: the seconds of a training step of several methods, measured side by side.

Runs trained on different machines, in other precisions, or on cores shared with other work cannot be
compared by their own wall clocks. Measured in one process, at the same load, on the same batch, each
method's seconds per training step put every run on one clock: its steps times its step's seconds
(:func:`hours_on_clock`). Notebook 10 (P6) draws Ki-Pode's and IPDF's validation curves so;
``benchmarks/bench_training_methods.py`` measures the same steps on a quiet machine.

Example:
    >>> hours_on_clock([0, 1800, 3600], 2.0)
    [0.0, 1.0, 2.0]
    >>> first_at_or_above([0.1, 0.2, 0.3], [-2.0, -1.0, 0.0], -1.5)
    0.2
    >>> last_at_or_before([0.1, 0.2, 0.3], [-2.0, -1.0, 0.0], 0.25)
    -1.0
"""

from __future__ import annotations

import copy
import json
import os
import statistics
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch

from kipode.checkpoint import default_model_path
from kipode.train import TrainState, train_step

__all__ = ["seconds_per_step", "hours_on_clock", "first_at_or_above", "last_at_or_before",
           "clock_key", "reference_clock_path", "load_reference_clock", "reference_step_seconds",
           "ledger_row"]


def seconds_per_step(methods: Mapping[str, object], batch: Mapping, *, steps: int = 3,
                     lr: float = 1e-4) -> dict[str, float]:
    """The median seconds of one training step (:func:`kipode.train.train_step`: forward, loss, backward,
    AdamW) of each method on ``batch``, float32, the images channels-last as :func:`kipode.train.fit`
    lays them out on the CPU.

    Each method's network is copied first (the caller's weights stay as they are) and takes one
    warm-up step; then the methods take their timed steps in turn, one of each per round, so that a
    load on the machine that changes while they are timed falls on all of them alike.

    Args:
        methods: name -> a :class:`kipode.methods.PoseMethod` (its network and its training options,
            IPDF's number of queries, say).
        batch: collated crops with what every method's loss reads (``"image"``, ``"target"``,
            ``"obj_id"``, ``"K"``, ``"R"``; :func:`kipode.data.loading.collate`).
        steps: timed steps of each method (at least 1).
        lr: the optimiser's peak learning rate (it does not change the step's cost).

    Returns:
        name -> seconds per step, in the order of ``methods``.

    Raises:
        ValueError: ``methods`` is empty or ``steps`` is below 1.
    """
    if not methods:
        raise ValueError("methods: need at least one method to time")
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps: need an int >= 1, got {steps!r}")
    runs = {}
    for name, method in methods.items():
        mine = copy.deepcopy(method)
        net = mine.network
        net.to(memory_format=torch.channels_last).train()
        state = TrainState.start(net, lr=lr, weight_decay=0.0, total_steps=steps + 1,
                                 steps_per_epoch=steps + 1)
        train_step(state, batch, memory_format=torch.channels_last, method=mine)  # warm-up
        runs[name] = (state, mine)
    times: dict[str, list[float]] = {name: [] for name in methods}
    for _ in range(steps):
        for name, (state, mine) in runs.items():
            t0 = time.perf_counter()
            train_step(state, batch, memory_format=torch.channels_last, method=mine)
            times[name].append(time.perf_counter() - t0)
    return {name: statistics.median(t) for name, t in times.items()}


def hours_on_clock(steps: Sequence[int], seconds: float) -> list[float]:
    """Training steps as hours on a clock of ``seconds`` per step."""
    return [s * seconds / 3600 for s in steps]


def first_at_or_above(hours: Sequence[float], values: Sequence[float], target: float) -> float | None:
    """The first of ``hours`` whose value is at least ``target`` (a validation curve reaching a score);
    ``None`` if none is."""
    return next((h for h, v in zip(hours, values) if v >= target), None)


def last_at_or_before(hours: Sequence[float], values: Sequence[float], budget: float) -> float | None:
    """The value of the last point at or before ``budget`` hours (where a curve stood then, ``hours``
    rising); ``None`` if the curve starts later."""
    before = [v for h, v in zip(hours, values) if h <= budget]
    return before[-1] if before else None


def clock_key(method: str, queries: int | None = None) -> str:
    """The reference clock's name for a method's training step: ``"kipode"``, or ``"ipdf/<queries>"``
    (IPDF's step costs more with more query rotations: ``72 * 8**s + 1`` at query level ``s``).

    Example:
        >>> clock_key("kipode"), clock_key("ipdf", 577)
        ('kipode', 'ipdf/577')
    """
    if method == "kipode":
        return "kipode"
    if method == "ipdf":
        if isinstance(queries, bool) or not isinstance(queries, int) or queries < 1:
            raise ValueError(f"queries: IPDF's step needs its number of query rotations, got {queries!r}")
        return f"ipdf/{queries}"
    raise ValueError(f"method: the reference clock times 'kipode' and 'ipdf', got {method!r}")


def reference_clock_path() -> Path:
    """The committed reference clock: ``data/models/reference_clock.json`` beside the shipped models
    (written by ``benchmarks/bench_training_methods.py --json`` on quiet cores)."""
    return default_model_path().parent / "reference_clock.json"


def load_reference_clock(path: str | os.PathLike | None = None) -> dict:
    """The reference clock's JSON: ``{"step_seconds": {clock_key: seconds per step}, "cpu", "date", ...}``.

    Raises:
        FileNotFoundError: no file at ``path``, with the command that writes one.
        ValueError: the file has no ``step_seconds`` table of positive numbers.
    """
    path = Path(path) if path is not None else reference_clock_path()
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no reference clock; write one on quiet cores with "
                                f"`.venv/bin/python benchmarks/bench_training_methods.py --json {path}`")
    clock = json.loads(path.read_text())
    table = clock.get("step_seconds") if isinstance(clock, dict) else None
    if not isinstance(table, dict) or not table or not all(
            isinstance(v, (int, float)) and v > 0 for v in table.values()):
        raise ValueError(f"{path}: needs a 'step_seconds' table of positive seconds per step, got {table!r}")
    return clock


def reference_step_seconds(meta: Mapping, clock: Mapping) -> float:
    """The reference clock's seconds per training step for the network a checkpoint's metadata describes.

    The clock times width 0.5, 64 px crops and batch 32 (the shipped setting); a checkpoint of another
    setting is refused rather than put on a clock that did not time it. Ki-Pode's heads (16 channels
    per object) differ between models of 5 and 8 objects by a 1 x 1 convolution, which the clock does
    not tell apart.

    Args:
        meta: a checkpoint's metadata (``"method"``, ``"width"``, ``"crop_size"``, ``"args"``).
        clock: :func:`load_reference_clock`'s dict.

    Raises:
        ValueError: the setting differs from the clock's, or the clock has no row for the network.
    """
    method = meta.get("method", "kipode")
    args = meta.get("args") or {}
    setting = (float(meta.get("width", args.get("width", 0.5))),
               int(meta.get("crop_size", args.get("crop_size", 64))), int(args.get("batch_size", 32)))
    timed = (float(clock.get("width", 0.5)), int(clock.get("crop_size", 64)),
             int(clock.get("batch_size", 32)))
    if setting != timed:
        raise ValueError(f"meta: width, crop size and batch {setting} are not the reference clock's {timed}")
    queries = 72 * 8 ** int(args.get("ipdf_queries_recursion", 2)) + 1 if method == "ipdf" else None
    key = clock_key(method, queries)
    table = clock["step_seconds"]
    if key not in table:
        raise ValueError(f"clock: no step time for {key!r}; it has {sorted(table)}")
    return float(table[key])


def ledger_row(budget: Mapping, meta: Mapping, clock: Mapping) -> dict:
    """One row of the compute ledger: a whole training budget on its own machine and on the reference clock.

    Args:
        budget: the budget's ``total`` (:func:`kipode.checkpoint.training_budget`: ``steps``,
            ``crops_seen``, ``images``, ``seconds``, ``precision``), over all stages.
        meta: the checkpoint's metadata, for its network (:func:`reference_step_seconds`).
        clock: :func:`load_reference_clock`'s dict.

    Returns:
        ``{"steps", "crops_seen", "images", "hours", "precision", "reference_step_seconds",
        "reference_hours"}``: ``hours`` on the machines that trained it, ``reference_hours`` its steps
        times the clock's seconds per step (float32 on the clock's machine).

    Example:
        >>> clock = {"step_seconds": {"kipode": 1.8}}
        >>> ledger_row({"steps": 2000, "seconds": 7200.0}, {"method": "kipode"}, clock)["reference_hours"]
        1.0
    """
    step_s = reference_step_seconds(meta, clock)
    steps = int(budget["steps"])
    seconds = budget.get("seconds")
    return {"steps": steps, "crops_seen": budget.get("crops_seen"), "images": budget.get("images"),
            "hours": None if seconds is None else float(seconds) / 3600, "precision": budget.get("precision"),
            "reference_step_seconds": step_s, "reference_hours": hours_on_clock([steps], step_s)[0]}
