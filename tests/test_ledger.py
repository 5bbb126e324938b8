"""Tests of kipode.ledger: the reference clock, a budget on it, and its record in a shipped checkpoint."""

from __future__ import annotations

import json

import pytest

from kipode.ledger import (
    clock_key,
    ledger_row,
    load_reference_clock,
    reference_clock_path,
    reference_step_seconds,
    with_reference_seconds,
)


def _clock(tmp_path, table, **extra):
    path = tmp_path / "clock.json"
    path.write_text(json.dumps({"step_seconds": table, "width": 0.5, "crop_size": 64, "batch_size": 32,
                                **extra}))
    return load_reference_clock(path)


def test_a_ledger_row_puts_each_network_on_its_own_row_of_the_clock(tmp_path):
    clock = _clock(tmp_path, {"kipode": 1.2, "ipdf/577": 0.4, "ipdf/4609": 3.6})
    kipode_meta = {"method": "kipode", "width": 0.5, "crop_size": 64, "args": {"batch_size": 32}}
    row = ledger_row({"steps": 6000, "crops_seen": 192000, "images": 2500, "seconds": 3600.0,
                      "precision": "bf16"}, kipode_meta, clock)
    assert row["reference_hours"] == pytest.approx(2.0) and row["hours"] == pytest.approx(1.0)
    assert (row["steps"], row["crops_seen"], row["images"], row["precision"]) == (6000, 192000, 2500, "bf16")
    # IPDF's step is the one of its query grid: level 1 -> 577 queries, level 2 -> 4 609
    for level, seconds in ((1, 0.4), (2, 3.6)):
        meta = {"method": "ipdf", "width": 0.5, "crop_size": 64,
                "args": {"batch_size": 32, "ipdf_queries_recursion": level}}
        assert reference_step_seconds(meta, clock) == seconds
        assert ledger_row({"steps": 1000, "seconds": None}, meta, clock)["hours"] is None


def test_the_reference_clock_refuses_what_it_did_not_time(tmp_path):
    clock = _clock(tmp_path, {"kipode": 1.2})
    with pytest.raises(ValueError, match="not the reference clock"):
        reference_step_seconds({"method": "kipode", "width": 1.0, "crop_size": 64, "args": {}}, clock)
    with pytest.raises(ValueError, match="no step time for 'ipdf/577'"):
        reference_step_seconds({"method": "ipdf", "args": {"ipdf_queries_recursion": 1}}, clock)
    with pytest.raises(ValueError, match="method"):
        clock_key("spyropose")
    with pytest.raises(FileNotFoundError, match="bench_training_methods.py --json"):
        load_reference_clock(tmp_path / "missing.json")
    with pytest.raises(ValueError, match="step_seconds"):
        _clock(tmp_path, {"kipode": -1.0})


def test_the_committed_reference_clock_loads_and_times_every_shipped_network():
    clock = load_reference_clock(reference_clock_path())
    assert {"kipode", "ipdf/577", "ipdf/4609"} <= set(clock["step_seconds"])
    # more query rotations cost IPDF more per step
    assert clock["step_seconds"]["ipdf/4609"] > clock["step_seconds"]["ipdf/577"]


def test_with_reference_seconds_puts_run_and_total_on_the_clock_and_keeps_an_unknown_total(tmp_path):
    clock = _clock(tmp_path, {"kipode": 0.5}, date="2026-12-22", cpu={"model": "AMD EPYC"})
    meta = {"method": "kipode", "width": 0.5, "crop_size": 64, "args": {"batch_size": 32}}
    b = with_reference_seconds({"run": {"steps": 100}, "total": {"steps": 300}}, meta, clock)
    assert (b["run"]["reference_seconds"], b["total"]["reference_seconds"]) == (50.0, 150.0)
    assert b["reference_clock"] == {"file": "reference_clock.json", "date": "2026-12-22", "cpu": "AMD EPYC",
                                    "step_seconds": 0.5}
    unknown = with_reference_seconds({"run": {"steps": 100}, "total": None}, meta, clock)
    assert unknown["total"] is None and unknown["run"]["reference_seconds"] == 50.0
