"""Tests of kipode.clock: training steps of several methods timed side by side, and curves on one clock."""

from __future__ import annotations

import pytest
import torch

from kipode.baselines.ipdf import IPDF
from kipode.clock import first_at_or_above, hours_on_clock, last_at_or_before, seconds_per_step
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

