"""Tests of kipode.clock: training steps of several methods timed side by side, and curves on one clock."""

from __future__ import annotations

import json

import pytest
import torch

from kipode.baselines.ipdf import IPDF
from kipode.clock import (
    clock_key,
    first_at_or_above,
    hours_on_clock,
    last_at_or_before,
    ledger_row,
    load_reference_clock,
    reference_step_seconds,
    seconds_per_step,
)
from kipode.data.loading import collate
from kipode.methods import IPDFMethod, KiPodeMethod
from kipode.model import KeypointUNet
from tests.test_train import N_KP, FakeCrops


def test_seconds_per_step_times_each_method_and_leaves_the_callers_networks_alone():
    data = FakeCrops(4)
    batch = collate([data[i] for i in range(4)])
    torch.manual_seed(0)
    unet = KeypointUNet([1, 2], N_KP, width=0.125)
    ipdf = IPDF([1, 2], width=0.125, hidden=16, layers=2, frequencies=1)
    before = {n: [p.detach().clone() for p in net.parameters()] for n, net in (("u", unet), ("i", ipdf))}
    unet.eval()
    got = seconds_per_step({"kipode": KiPodeMethod(unet, data.keypoints),
                            "ipdf": IPDFMethod(ipdf, queries_recursion=0)}, batch, steps=1)
    assert list(got) == ["kipode", "ipdf"] and all(s > 0 for s in got.values())
    for n, net in (("u", unet), ("i", ipdf)):
        assert all(torch.equal(a, b) for a, b in zip(before[n], net.parameters()))
    assert not unet.training  # the copy trained, not the caller's network


def test_seconds_per_step_refuses_what_it_cannot_time():
    with pytest.raises(ValueError, match="methods"):
        seconds_per_step({}, {})
    with pytest.raises(ValueError, match="steps"):
        seconds_per_step({"a": object()}, {}, steps=0)


def test_a_curve_on_the_clock():
    hours = hours_on_clock([155, 310, 465], 3600 / 155)
    assert hours == pytest.approx([1.0, 2.0, 3.0])
    values = [-1.3, -1.2, -0.9]
    assert first_at_or_above(hours, values, -1.25) == pytest.approx(2.0)
    assert first_at_or_above(hours, values, 0.0) is None
    assert last_at_or_before(hours, values, 2.5) == -1.2
    assert last_at_or_before(hours, values, 0.5) is None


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
