"""One clock for training runs: the seconds of a training step of several methods, measured side by side.

Runs trained on different machines, in other precisions, or on cores shared with other work cannot be
compared by their own wall clocks. Measured in one process, at the same load, on the same batch, each
method's seconds per training step put every run on one clock: its steps times its step's seconds
(:func:`hours_on_clock`). Notebook 10 (P6) draws Ki-Pode's and IPDF's validation curves so;
``benchmarks/bench_training_methods.py`` measures the same steps on a quiet machine, and the clock it
commits is the one the compute ledger reads (:mod:`kipode.ledger`).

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
import statistics
import time
from collections.abc import Mapping, Sequence

import torch

from kipode.train import TrainState, train_step

__all__ = ["seconds_per_step", "hours_on_clock", "first_at_or_above", "last_at_or_before"]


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

