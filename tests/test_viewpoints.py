"""Tests of kipode.viewpoints: where a camera sees an object from, and heatmap widths by viewpoint."""

from __future__ import annotations

import math

import pytest
import torch

from kipode import so3
from kipode.viewpoints import ViewpointWidths, viewing_directions
from tests.helpers import GEN, T_OBJ, one_thread  # noqa: F401  (autouse fixture: one intra-op thread)

F64 = torch.float64
EYE = torch.eye(3, dtype=F64)
ORIGIN = torch.zeros(3, dtype=F64)


def orbit(deg: float, distance: float = 0.5) -> tuple[torch.Tensor, torch.Tensor]:
    """``(cam_R_world, cam_t_world)`` of a camera on a circle about the world's y axis through the object
    at ``T_OBJ``, looking at it from ``distance``."""
    a = math.radians(deg)
    centre = T_OBJ + distance * torch.tensor([math.sin(a), 0.0, -math.cos(a)], dtype=F64)
    forward = (T_OBJ - centre) / (T_OBJ - centre).norm()
    down = torch.tensor([0.0, 1.0, 0.0], dtype=F64)
    cam_R_world = torch.stack([torch.linalg.cross(down, forward), down, forward])
    return cam_R_world, -cam_R_world @ centre


def test_viewing_directions_point_from_the_object_to_the_camera():
    R0 = so3.random_rotations(1, generator=GEN(3), dtype=F64)[0]
    for deg in (0.0, 70.0, 200.0):
        cam_R_world, cam_t_world = orbit(deg)
        centre = -cam_R_world.T @ cam_t_world
        got = viewing_directions(cam_R_world @ R0, cam_R_world @ T_OBJ + cam_t_world)
        torch.testing.assert_close(got, R0.T @ (centre - T_OBJ) / 0.5, atol=1e-12, rtol=0)
    with pytest.raises(ValueError, match="cam_t_obj: a camera at the object's origin"):
        viewing_directions(EYE, ORIGIN)


AXES = torch.cat([EYE, -EYE]).to(F64)  # (6, 3): x, y, z, -x, -y, -z


def test_viewpoint_widths_interpolate_log_widths_between_the_views():
    widths = torch.tensor([[1.0, 2.0]] * 3 + [[4.0, 8.0]] * 3, dtype=F64)  # +axes 1 px / 2 px, -axes 4 / 8
    m = ViewpointWidths(AXES * 3.0, widths, kappa=30.0)  # directions are normalised
    torch.testing.assert_close(m(AXES), widths, atol=1e-9, rtol=0)  # at a view: its widths
    between = torch.tensor([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]], dtype=F64)  # halfway between +x and -x ...
    m2 = ViewpointWidths(between, widths[[0, 3]], kappa=4.0)
    torch.testing.assert_close(m2(torch.tensor([[0.0, 1.0, 0.0]], dtype=F64)),
                               torch.tensor([[2.0, 4.0]], dtype=F64))  # ... the geometric mean of the two
    flat = ViewpointWidths(AXES, torch.full((6, 5), 2.5, dtype=F64))
    torch.testing.assert_close(flat(torch.randn(7, 3, dtype=F64, generator=GEN(0))), torch.full((7, 5), 2.5,
                                                                                                  dtype=F64))
    for kw, match in ((dict(directions=AXES, widths=torch.zeros(6, 2)), "widths: must be finite positive"),
                      (dict(directions=AXES, widths=torch.ones(5, 2)), "widths"),
                      (dict(directions=torch.zeros(6, 3), widths=torch.ones(6, 2)), "directions: a zero"),
                      (dict(directions=AXES, widths=torch.ones(6, 2), kappa=0), "kappa")):
        with pytest.raises(ValueError, match=match):
            ViewpointWidths(**kw)
