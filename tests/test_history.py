"""Tests of kipode.history: reading fit's log back, joining a staged training's histories."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from kipode.history import join_histories, parse_fit_log

MODELS = Path(__file__).resolve().parents[1] / "data" / "models"

LOG = """===== a header line, skipped
init: weights from x.pt (trained 10 steps)
step 1/3 epoch 0.50 loss 110.500 lr 1.00e-03 50.0 img/s
step 2/3 epoch 1.00 loss 100.250 lr 5.00e-04 60.0 img/s
[val] step 2: meanLL +1.234 (recursion 2, 25 crops, 4.4 s)  box +4.01  clamp -0.50
done: 2 steps in 0.5 min; 60.0 training img/s; checkpoints in runs/a
step 1/2 epoch 0.50 loss 90.000 lr 1.00e-03 50.0 img/s
step 2/2 epoch 1.00 loss 80.000 lr 5.00e-04 50.0 img/s
resumed from runs/b/last.pt at step 1 (epoch 0, step 1 of 2)
step 2/2 epoch 1.00 loss 85.000 lr 5.00e-04 50.0 img/s
"""


def test_parse_fit_log_reads_runs_records_and_resumes():
    runs = parse_fit_log(LOG)
    assert len(runs) == 2
    a, b = runs
    assert [r["step"] for r in a["train"]] == [1, 2] and a["train"][1]["loss"] == 100.25
    assert a["train"][0]["lr"] == 1e-3 and a["train"][1]["images_per_s"] == 60.0
    assert a["val"] == [{"step": 2, "mean_ll": 1.234, "objects": {"box": 4.01, "clamp": -0.5}, "n": 25}]
    assert a["seconds"] == 30.0 and a["step"] == 2 and a["val_recursion"] == 2
    # the second run has no done: line (unfinished) and replays step 2 after a resume: the later record wins
    assert b["seconds"] is None and [(r["step"], r["loss"]) for r in b["train"]] == [(1, 90.0), (2, 85.0)]
    assert parse_fit_log("no records here\n") == []
    with pytest.raises(TypeError, match="text"):
        parse_fit_log(b"step 1/1")


def test_parse_fit_log_agrees_with_the_shipped_history():
    """The shipped log's last run, read back, is the checkpoint's own history to the log's rounding."""
    runs = parse_fit_log((MODELS / "train.log").read_text())
    last = json.loads((MODELS / "default_history.json").read_text())
    assert len(runs) == 10 and all(r["step"] == 400 for r in runs)
    got, want = runs[-1], last
    assert [r["step"] for r in got["train"]] == [r["step"] for r in want["train"]]
    for g, w in zip(got["train"], want["train"]):
        assert abs(g["loss"] - w["loss"]) <= 5e-4 and math.isclose(g["lr"], w["lr"], rel_tol=5e-3)
    assert abs(got["val"][0]["mean_ll"] - want["val"][0]["mean_ll"]) <= 5e-4
    assert abs(got["seconds"] - want["seconds"]) <= 3.0  # the log gives minutes to 0.1


def _run(steps, losses, seconds, *, lr=1e-3, val=(), floor=None):
    return {"train": [{"step": s, "loss": x, "lr": lr} for s, x in zip(steps, losses)],
            "val": [{"step": s, "mean_ll": m, "objects": o} for s, m, o in val],
            "seconds": seconds, "entropy_floor": floor, "val_recursion": 2}


def test_join_histories_known_answer():
    stage1 = [_run([25, 50, 60], [10.0, 20.0, 40.0], 3600.0, lr=2e-3, val=[(60, 1.0, {"a": 1.0})],
                   floor=45.4)]
    stage2 = [_run([10, 20], [5.0, 7.0], 1800.0, val=[(20, 2.0, {"a": 2.0, "b": 3.0})], floor=6.6),
              _run([10, 20], [5.0, 7.0], 1800.0, val=[(20, 2.5, {"a": 2.5, "b": 3.5})])]
    j = join_histories([stage1, stage2], info=[{"sigma": 1.0}, {"sigma": 0.25}], block=2)
    t, v = j["train"], j["val"]
    assert t["step"] == [50, 60, 80, 100] and t["stage"] == [1, 1, 2, 2]
    # the block's loss weights each record by the steps it covers: (25 * 10 + 25 * 20) / 50, then 40 alone
    assert t["loss"] == [15.0, 40.0, 6.0, 6.0]
    assert t["hours"] == [0.8333, 1.0, 1.5, 2.0] and t["lr"] == [2e-3, 2e-3, 1e-3, 1e-3]
    assert v["step"] == [60, 80, 100] and v["stage"] == [1, 2, 2] and v["mean_ll"] == [1.0, 2.0, 2.5]
    assert v["objects"] == {"a": [1.0, 2.0, 2.5], "b": [None, 3.0, 3.5]} and v["hours"] == [1.0, 1.5, 2.0]
    s1, s2 = j["stages"]
    assert (s1["start_step"], s1["steps"], s1["runs"], s1["hours"], s1["peak_lr"]) == (0, 60, 1, 1.0, 2e-3)
    assert (s2["start_step"], s2["steps"], s2["runs"]) == (60, 40, 2)
    assert (s2["start_hours"], s2["hours"]) == (1.0, 1.0)
    assert (s1["entropy_floor"], s2["entropy_floor"], s1["sigma"], s2["sigma"]) == (45.4, 6.6, 1.0, 0.25)
    one = join_histories([stage1], block=1)  # block 1 keeps every log record
    assert one["train"]["loss"] == [10.0, 20.0, 40.0] and one["train"]["step"] == [25, 50, 60]


def test_join_histories_rejects_bad_input():
    good = [[_run([1], [1.0], 1.0)]]
    with pytest.raises(ValueError, match="block"):
        join_histories(good, block=0)
    with pytest.raises(ValueError, match="stages"):
        join_histories([[]])
    with pytest.raises(ValueError, match="info"):
        join_histories(good, info=[{}, {}])
    with pytest.raises(ValueError, match=r"stages\[0\]\[0\].*seconds"):
        join_histories([[{**good[0][0], "seconds": None}]])
    with pytest.raises(ValueError, match="no step"):
        join_histories([[{"train": [], "val": [], "seconds": 1.0}]])


def test_the_shipped_stage_record_matches_the_readme_and_the_model():
    """default_stages.json: 8 stages, 68 339 steps, about 11.2 h, ending where default.pt's run did."""
    rec = json.loads((MODELS / "default_stages.json").read_text())
    last = json.loads((MODELS / "default_history.json").read_text())
    stages = rec["stages"]
    assert [s["stage"] for s in stages] == list(range(1, 9)) and stages[-1]["runs"] == 10
    assert [s["steps"] for s in stages] == [9920, 5936, 8928, 11148, 8907, 10500, 9000, 4000]
    assert sum(s["steps"] for s in stages) == 68339 == rec["train"]["step"][-1] == rec["val"]["step"][-1]
    assert abs(sum(s["hours"] for s in stages) - 11.2) < 0.05
    assert [s["sigma"] for s in stages] == [1, 1, 1, 1, 1, 1, 0.25, 0.25]
    assert math.isclose(rec["val"]["mean_ll"][-1], last["val"][-1]["mean_ll"], abs_tol=5e-4)
    assert all(b > a for a, b in zip(rec["train"]["step"], rec["train"]["step"][1:]))
    assert (MODELS / "default_stages.json").stat().st_size < 100_000
