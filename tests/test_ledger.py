"""Tests of kipode.ledger: the reference clock, a budget on it, and its record in a shipped checkpoint."""

from __future__ import annotations

import json

import pytest

from kipode.baselines.ipdf import IPDF
from kipode.ledger import (
    ledger_row,
    load_reference_clock,
    reference_clock_path,
    reference_step_seconds,
    with_reference_seconds,
)
from kipode.methods import IPDFMethod, KiPodeMethod

SETTING = {"width": 0.5, "crop_size": 64, "args": {"batch_size": 32}}  # the clock's setting


def _clock(tmp_path, table, **extra):
    path = tmp_path / "clock.json"
    path.write_text(json.dumps({"step_seconds": table, "width": 0.5, "crop_size": 64, "batch_size": 32,
                                **extra}))
    return load_reference_clock(path)


def test_each_method_names_its_own_row_of_the_clock():
    net = IPDF([1], width=0.125, hidden=8, layers=1, frequencies=1)
    # IPDF's step scores the truth and 72 * 8**s grid rotations: its cost depends on the query level
    assert [IPDFMethod(net, queries_recursion=s).clock_key for s in (0, 1, 2)] == ["ipdf/73", "ipdf/577",
                                                                                   "ipdf/4609"]
    assert KiPodeMethod.clock_key == "kipode"


def test_a_ledger_row_is_the_budget_on_its_machine_and_on_the_clock(tmp_path):
    clock = _clock(tmp_path, {"kipode": 1.2, "ipdf/577": 0.4, "ipdf/4609": 3.6})
    row = ledger_row({"steps": 6000, "crops_seen": 192000, "images": 2500, "seconds": 3600.0,
                      "precision": "bf16"}, "kipode", SETTING, clock)
    assert row["reference_hours"] == pytest.approx(2.0) and row["hours"] == pytest.approx(1.0)
    assert (row["steps"], row["crops_seen"], row["images"], row["precision"]) == (6000, 192000, 2500, "bf16")
    assert reference_step_seconds("ipdf/4609", SETTING, clock) == 3.6
    assert ledger_row({"steps": 1000, "seconds": None}, "ipdf/577", SETTING, clock)["hours"] is None


def test_the_reference_clock_refuses_what_it_did_not_time(tmp_path):
    clock = _clock(tmp_path, {"kipode": 1.2})
    with pytest.raises(ValueError, match="not the reference clock"):
        reference_step_seconds("kipode", {"width": 1.0, "crop_size": 64, "args": {}}, clock)
    with pytest.raises(ValueError, match="no step time for 'ipdf/577'"):
        reference_step_seconds("ipdf/577", SETTING, clock)
    with pytest.raises(FileNotFoundError, match="bench_training_methods.py --json"):
        load_reference_clock(tmp_path / "missing.json")
    with pytest.raises(ValueError, match="step_seconds"):
        _clock(tmp_path, {"kipode": -1.0})
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="bad.json: not valid JSON"):
        load_reference_clock(tmp_path / "bad.json")


def test_the_committed_reference_clock_loads_and_times_every_shipped_network():
    clock = load_reference_clock(reference_clock_path())
    assert {"kipode", "ipdf/577", "ipdf/4609"} <= set(clock["step_seconds"])
    # more query rotations cost IPDF more per step
    assert clock["step_seconds"]["ipdf/4609"] > clock["step_seconds"]["ipdf/577"]


def test_with_reference_seconds_puts_run_and_total_on_the_clock_and_keeps_an_unknown_total(tmp_path):
    clock = _clock(tmp_path, {"kipode": 0.5}, date="2026-12-22", cpu={"model": "AMD EPYC"})
    b = with_reference_seconds({"run": {"steps": 100}, "total": {"steps": 300}}, "kipode", SETTING, clock)
    assert (b["run"]["reference_seconds"], b["total"]["reference_seconds"]) == (50.0, 150.0)
    assert b["reference_clock"] == {"file": "reference_clock.json", "key": "kipode", "date": "2026-12-22",
                                    "cpu": "AMD EPYC", "step_seconds": 0.5}
    unknown = with_reference_seconds({"run": {"steps": 100}, "total": None}, "kipode", SETTING, clock)
    assert unknown["total"] is None and unknown["run"]["reference_seconds"] == 50.0
