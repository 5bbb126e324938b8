"""Training records: read a log of :func:`kipode.train.fit`, join the histories of a staged training.

A model trained in stages (each stage started from the weights the one before ended with, a fresh
optimiser and schedule each time, see ``data/models/README.md``) leaves one history per run, each
counting its steps from 0. :func:`join_histories` lays them end to end on one axis of cumulative
steps and training hours and shrinks them to a compact record (a mean loss per block of log
intervals), small enough to ship beside the model (``data/models/default_stages.json``), which
:func:`kipode.viz.plot_stage_history` draws. A run whose history was not kept can be read back from
its log with :func:`parse_fit_log`.

The joined record, plain JSON::

    {"stages": [{"stage", "runs", "start_step", "steps", "start_hours", "hours", "peak_lr",
                 "entropy_floor", "val_recursion", ...}, ...],
     "train": {"step": [...], "hours": [...], "stage": [...], "loss": [...], "lr": [...]},
     "val": {"step": [...], "hours": [...], "stage": [...], "mean_ll": [...],
             "objects": {name: [...]}}}

``step`` is cumulative (the first stage's step 25 is 25, the second stage's step 25 is the first
stage's length + 25); ``hours`` is the cumulative training time, interpolated linearly in steps
within each run; ``loss`` is Eq. 7 in nats, ``mean_ll`` the validation meanLL in nats.

Example:
    >>> runs = parse_fit_log("step 1/2 epoch 0.50 loss 110.000 lr 1.00e-03 50.0 img/s\\n"
    ...                      "step 2/2 epoch 1.00 loss 100.000 lr 5.00e-04 50.0 img/s\\n"
    ...                      "done: 2 steps in 0.1 min; 50.0 training img/s; checkpoints in x")
    >>> joined = join_histories([runs, runs], block=2)
    >>> joined["train"]["step"], joined["train"]["loss"], joined["train"]["hours"]
    ([2, 4], [105.0, 105.0], [0.0017, 0.0033])
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence

__all__ = ["parse_fit_log", "join_histories"]

_NUM = r"[-+\d.eE]+|nan|inf"
_STEP = re.compile(rf"^step (\d+)/(\d+) epoch ([\d.]+) loss ({_NUM}) lr ({_NUM}) ([\d.]+) img/s")
_VAL = re.compile(r"^\[val\] step (\d+): meanLL ([-+\d.]+|[-+]?nan) "
                  r"\(recursion (\d+), (\d+) crops, [\d.]+ s\)\s*(.*)$")
_OBJ = re.compile(r"(\S+) ([-+][\d.]+)")
_DONE = re.compile(r"^done: (\d+) steps in ([\d.]+) min")


def _new_run() -> dict:
    return {"train": [], "val": [], "seconds": None, "step": 0, "val_recursion": None}


def _close(run: dict) -> dict:
    steps = [r["step"] for r in run["train"]] + [r["step"] for r in run["val"]]
    run["step"] = max([run["step"], *steps])
    return run


def parse_fit_log(text: str) -> list[dict]:
    """The histories of the runs in a log written by :func:`kipode.train.fit` (its ``log`` lines).

    Reads the three kinds of line ``fit`` writes: ``step S/T epoch E loss L lr LR X img/s``,
    ``[val] step S: meanLL M (recursion R, n crops, s s)  name +v ...`` and ``done: S steps in
    M min; ...``; every other line (data, init, resume notes, headers) is skipped. A ``done:`` line
    ends a run; lines after the last one form a last, unfinished run (``seconds`` None). A step
    logged again (a run resumed from an earlier checkpoint) replaces the records from that step on.

    Args:
        text: the log, one line per record.

    Returns:
        One history per run, in order: ``{"train": [{"step", "epoch", "loss", "lr",
        "images_per_s"}], "val": [{"step", "mean_ll", "objects": {name: meanLL}, "n"}],
        "seconds": float | None, "step": int, "val_recursion": int | None}``; losses and meanLLs
        in nats, the learning rate as logged (3 significant digits), ``seconds`` from the ``done:``
        line (0.1 min resolution). Empty when the log holds no record.
    """
    if not isinstance(text, str):
        raise TypeError(f"text: expected the log as a str, got {type(text).__name__}")
    runs, run = [], _new_run()
    for line in text.splitlines():
        line = line.strip()
        if m := _STEP.match(line):
            step = int(m.group(1))
            run["train"] = [r for r in run["train"] if r["step"] < step]  # a resumed run replays these
            run["val"] = [r for r in run["val"] if r["step"] < step]
            run["train"].append({"step": step, "epoch": float(m.group(3)), "loss": float(m.group(4)),
                                 "lr": float(m.group(5)), "images_per_s": float(m.group(6))})
        elif m := _VAL.match(line):
            run["val"].append({"step": int(m.group(1)), "mean_ll": float(m.group(2)),
                               "objects": {k: float(v) for k, v in _OBJ.findall(m.group(5))},
                               "n": int(m.group(4))})
            run["val_recursion"] = int(m.group(3))
        elif m := _DONE.match(line):
            run["seconds"] = 60.0 * float(m.group(2))
            run["step"] = int(m.group(1))
            runs.append(_close(run))
            run = _new_run()
    if run["train"] or run["val"]:
        runs.append(_close(run))
    return runs


def _sig(x: float, digits: int = 3) -> float:
    """``x`` rounded to ``digits`` significant digits (the learning rates)."""
    if x == 0 or not math.isfinite(x):
        return float(x)
    return round(x, digits - 1 - int(math.floor(math.log10(abs(x)))))


def join_histories(stages: Sequence[Sequence[Mapping]], *, info: Sequence[Mapping] | None = None,
                   block: int = 4) -> dict:
    """One compact record of a staged training: its runs end to end, the loss averaged over blocks.

    Args:
        stages: for each stage, its runs in order, each a history of :func:`kipode.train.fit`
            (``history.json``, a checkpoint's ``meta["history"]``) or of :func:`parse_fit_log`:
            ``{"train": [{"step", "loss", "lr"}, ...], "val": [{"step", "mean_ll", "objects"}, ...],
            "seconds": float, "step": int (optional), "entropy_floor": nats (optional),
            "val_recursion": int (optional)}``. Every run must have ``seconds``.
        info: optional, one mapping per stage merged into its entry of ``"stages"`` (e.g. the
            target width ``sigma`` in pixels, the number of validation crops, a note on the data).
        block: log records per point of the compact record (a run's last block may be shorter):
            its loss is the mean over the block's steps (each log record weighted by the steps it
            covers), its step, hours and learning rate those of its last record.

    Returns:
        ``{"stages": [...], "train": {...}, "val": {...}}``, the record described in the module's
        docstring: steps cumulative (int), hours cumulative (4 decimals), losses in nats (2
        decimals), learning rates to 3 significant digits, meanLLs in nats (3 decimals).
    """
    if not isinstance(block, int) or isinstance(block, bool) or block < 1:
        raise ValueError(f"block: expected a positive int (log records per point), got {block!r}")
    if not stages or any(not runs for runs in stages):
        raise ValueError("stages: expected at least one stage, each with at least one run")
    if info is not None and len(info) != len(stages):
        raise ValueError(f"info: expected one mapping per stage ({len(stages)}), got {len(info)}")
    train = {"step": [], "hours": [], "stage": [], "loss": [], "lr": []}
    val = {"step": [], "hours": [], "stage": [], "mean_ll": [], "objects": {}}
    entries, step0, sec0 = [], 0, 0.0
    for k, runs in enumerate(stages, start=1):
        start_step, start_sec, lrs = step0, sec0, []
        for j, run in enumerate(runs, start=1):
            where = f"stages[{k - 1}][{j - 1}]"
            seconds = run.get("seconds")
            if seconds is None or not math.isfinite(float(seconds)) or float(seconds) < 0:
                raise ValueError(f"{where}: needs its training time 'seconds' (>= 0), got {seconds!r}")
            recs = sorted(run.get("train", []), key=lambda r: r["step"])
            vals = sorted(run.get("val", []), key=lambda r: r["step"])
            n_steps = max([int(run.get("step") or 0)] + [int(r["step"]) for r in recs + vals])
            if n_steps < 1:
                raise ValueError(f"{where}: holds no step (no 'train' or 'val' record and no 'step')")

            def hours(step, _t0=sec0, _n=n_steps, _sec=float(seconds)):  # cumulative, linear in steps
                return round((_t0 + _sec * step / _n) / 3600.0, 4)

            prev = 0
            for b in range(0, len(recs), block):
                chunk = recs[b:b + block]
                widths = []
                for r in chunk:
                    widths.append(max(int(r["step"]) - prev, 1))
                    prev = int(r["step"])
                loss = sum(w * float(r["loss"]) for w, r in zip(widths, chunk)) / sum(widths)
                last = chunk[-1]
                train["step"].append(step0 + int(last["step"]))
                train["hours"].append(hours(int(last["step"])))
                train["stage"].append(k)
                train["loss"].append(round(loss, 2))
                train["lr"].append(_sig(float(last["lr"])))
                lrs += [float(r["lr"]) for r in chunk]
            for r in vals:
                val["step"].append(step0 + int(r["step"]))
                val["hours"].append(hours(int(r["step"])))
                val["stage"].append(k)
                val["mean_ll"].append(round(float(r["mean_ll"]), 3))
                for name, v in r.get("objects", {}).items():
                    col = val["objects"].setdefault(name, [None] * (len(val["step"]) - 1))
                    col.append(round(float(v), 3))
                for col in val["objects"].values():  # objects this record lacks: None
                    col.extend([None] * (len(val["step"]) - len(col)))
            step0 += n_steps
            sec0 += float(seconds)
        first = runs[0]
        entry = {"stage": k, "runs": len(runs), "start_step": start_step, "steps": step0 - start_step,
                 "start_hours": round(start_sec / 3600.0, 4), "hours": round((sec0 - start_sec) / 3600.0, 4),
                 "peak_lr": _sig(max(lrs)) if lrs else None,
                 "entropy_floor": (round(float(first["entropy_floor"]), 3)
                                   if first.get("entropy_floor") is not None else None),
                 "val_recursion": first.get("val_recursion")}
        if info is not None:
            entry.update(dict(info[k - 1]))
        entries.append(entry)
    return {"stages": entries, "train": train, "val": val}
