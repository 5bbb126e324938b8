"""Tests of kipode.render: analytic frames, perspective correctness, symmetries, scenes, visibility."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image

from kipode._checks import ShapeError
from kipode.camera import project
from kipode.data.synthetic import random_rotation
from kipode.keypoints import farthest_point_sampling
from kipode.objects import make_object
from kipode.rendering import keypoint_visibility, render, render_scene
from tests.helpers import BATCH_SHAPES

K128 = np.array([[100.0, 0, 63.5], [0, 100.0, 63.5], [0, 0, 1]])
K128_F200 = np.array([[200.0, 0, 63.5], [0, 200.0, 63.5], [0, 0, 1]])  # the same frame, zoomed in
HEADLIGHT = np.array([0.0, 0.0, -1.0])


def _square(s: float = 0.05, colour=(200, 100, 50)) -> trimesh.Trimesh:
    """A square in the z = 0 plane whose front (outward normal -z) faces a camera looking along +z."""
    v = np.array([[-s, -s, 0], [s, -s, 0], [s, s, 0], [-s, s, 0]], dtype=np.float64)
    mesh = trimesh.Trimesh(v, [[0, 2, 1], [0, 3, 2]], process=False)
    mesh.visual = trimesh.visual.ColorVisuals(mesh=mesh, face_colors=np.tile([*colour, 255], (2, 1)))
    return mesh


def _rot_y(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def _rot_z(a: float) -> np.ndarray:
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def test_fronto_parallel_square_is_exact():
    out = render(_square(), np.eye(3), [0, 0, 0.5], K128, 128, 128, light=HEADLIGHT)
    # u = 100 X / 0.5 + 63.5 spans [53.5, 73.5]: pixel centres 54 ... 73, 20 x 20 pixels.
    assert out.mask.sum() == 400
    assert out.mask[54:74, 54:74].all()
    assert np.allclose(out.depth[out.mask], 0.5, atol=1e-7) and (out.depth[~out.mask] == 0).all()
    assert (out.rgb[out.mask] == [200, 100, 50]).all() and (out.rgb[~out.mask] == 0).all()
    assert out.rgb.dtype == np.uint8 and out.depth.dtype == np.float32 and out.mask.dtype == bool
    assert out["rgb"] is out.rgb  # also readable as a dict


def test_back_faces_are_culled():
    sq = _square()
    flipped = trimesh.Trimesh(sq.vertices, sq.faces[:, ::-1], process=False)
    assert not render(flipped, np.eye(3), [0, 0, 0.5], K128, 128, 128).mask.any()


def test_lambert_shading():
    R = _rot_y(60.0)  # the square's normal is 60 degrees off the light
    out = render(_square(colour=(200, 200, 200)), R, [0, 0, 0.5], K128, 128, 128, light=HEADLIGHT,
                 ambient=0.2)
    want = 200 * (0.2 + 0.8 * np.cos(np.deg2rad(60.0)))
    assert np.abs(out.rgb[out.mask].astype(float) - want).max() <= 0.51


def test_perspective_correct_depth_and_texture():
    # A textured square tilted by 60 degrees: its texture is a horizontal gradient (red = column).
    s = 0.05
    tex = np.zeros((4, 256, 3), dtype=np.uint8)
    tex[..., 0] = np.arange(256, dtype=np.uint8)[None]
    v = np.array([[-s, -s, 0], [s, -s, 0], [s, s, 0], [-s, s, 0]], dtype=np.float64)
    uv = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], dtype=np.float64)
    mesh = trimesh.Trimesh(v, [[0, 2, 1], [0, 3, 2]], process=False)
    mesh.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(tex))
    R, t = _rot_y(60.0), np.array([0.0, 0.0, 0.3])
    out = render(mesh, R, t, K128, 128, 128, ambient=1.0)
    vs, us = np.nonzero(out.mask)
    assert len(us) > 300
    # Analytic ray-plane intersection at each covered pixel centre.
    rays = np.stack([us, vs, np.ones_like(us)], 1).astype(float) @ np.linalg.inv(K128).T  # Z = 1
    n = R @ np.array([0.0, 0.0, 1.0])
    Z = (n @ t) / (rays @ n)
    assert np.abs(out.depth[vs, us] - Z).max() < 1e-5
    X_obj = (rays * Z[:, None] - t) @ R  # back to the object frame
    u_tex = (X_obj[:, 0] + s) / (2 * s)
    want = np.clip(u_tex * 256 - 0.5, 0, 255)
    err = np.abs(out.rgb[vs, us, 0].astype(float) - want)
    assert err.max() <= 1.5
    # An affine (not perspective-correct) interpolation would be off by many levels here.
    b = np.clip((us - us.min()) / max(us.max() - us.min(), 1), 0, 1) * 255
    assert np.abs(b - want).max() > 20


def test_textured_obj_with_png_renders_its_texture(tmp_path):
    # Quadrants of the texture image: top-left red, top-right blue, bottom-left green, bottom-right white.
    tex = np.zeros((64, 64, 3), dtype=np.uint8)
    tex[:32, :32] = (255, 0, 0)
    tex[:32, 32:] = (0, 0, 255)
    tex[32:, :32] = (0, 255, 0)
    tex[32:, 32:] = (255, 255, 255)
    Image.fromarray(tex).save(tmp_path / "quad.png")
    (tmp_path / "quad.mtl").write_text("newmtl mat\nKd 1 1 1\nmap_Kd quad.png\n")
    s = 0.05
    (tmp_path / "quad.obj").write_text(
        "mtllib quad.mtl\nusemtl mat\n"
        f"v {-s} {-s} 0\nv {s} {-s} 0\nv {s} {s} 0\nv {-s} {s} 0\n"
        "vt 0 1\nvt 1 1\nvt 1 0\nvt 0 0\n"
        "f 1/1 3/3 2/2\nf 1/1 4/4 3/3\n")
    from kipode.objects import load_mesh

    mesh = load_mesh(tmp_path / "quad.obj")
    assert mesh.visual.kind == "texture"
    out = render(mesh, np.eye(3), [0, 0, 0.5], K128, 128, 128, ambient=1.0)
    assert out.mask.sum() == 400
    # Camera y points down: the object's -y half is the image's top half.
    quads = {"tl": out.rgb[55:62, 55:62], "tr": out.rgb[55:62, 66:73],
             "bl": out.rgb[66:73, 55:62], "br": out.rgb[66:73, 66:73]}
    want = {"tl": (255, 0, 0), "tr": (0, 0, 255), "bl": (0, 255, 0), "br": (255, 255, 255)}
    for k, colour in want.items():
        assert np.abs(quads[k].reshape(-1, 3).astype(int) - colour).max() <= 2, k


@pytest.mark.parametrize("name", ["box", "clamp", "can", "bowl", "mug"])
def test_keypoint_projections_fall_on_the_mask(name):
    o = make_object(name)
    kp = farthest_point_sampling(o.mesh, 16, seed=0).double()
    rng = np.random.default_rng(1)
    for _ in range(3):
        R = random_rotation(rng)
        t = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), 0.6])
        out = render(o.mesh, R, t, K128_F200, 128, 128)
        uv = project(kp @ torch.from_numpy(R).T + torch.from_numpy(t), torch.from_numpy(K128_F200))
        px = np.round(uv.numpy()).astype(int)
        # A keypoint on the silhouette's rim may round to a pixel just outside: allow one pixel.
        m = out.mask
        dil = m.copy()
        dil[1:] |= m[:-1]
        dil[:-1] |= m[1:]
        dil[:, 1:] |= dil[:, :-1].copy()
        dil[:, :-1] |= dil[:, 1:].copy()
        assert dil[px[:, 1], px[:, 0]].all()


@pytest.mark.parametrize("name", ["clamp", "bowl"])
def test_render_at_T_times_S_equals_render_at_T(name):
    o = make_object(name)
    S_all = o.symmetries().numpy()
    rng = np.random.default_rng(0)
    K = np.array([[266.7, 0, 79.5], [0, 266.9, 59.5], [0, 0, 1]])  # YCB-V's camera at a quarter size
    for _ in range(2):
        R = random_rotation(rng)
        t = np.array([0.0, 0.0, 0.7])
        ref = render(o.mesh, R, t, K, 160, 120, seed=3)
        for S in S_all[1:][:: max(1, len(S_all) // 6)]:
            out = render(o.mesh, R @ S, t, K, 160, 120, seed=3)
            n = ref.mask.sum()
            assert (out.mask != ref.mask).sum() <= max(2, 0.005 * n)
            colour_diff = np.abs(out.rgb.astype(int) - ref.rgb).max(-1) > 3
            assert colour_diff.sum() <= max(2, 0.01 * n)


def test_box_texture_breaks_its_geometric_symmetry():
    # The box's shape is symmetric under 180 degrees about z; its print is not.
    o = make_object("box")
    R = _rot_y(20.0)
    t = np.array([0.0, 0.0, 0.5])
    a = render(o.mesh, R, t, K128_F200, 128, 128, light=HEADLIGHT)
    b = render(o.mesh, R @ _rot_z(np.pi), t, K128_F200, 128, 128, light=HEADLIGHT)
    assert (a.mask != b.mask).sum() <= 0.005 * a.mask.sum()  # same silhouette
    assert (np.abs(a.rgb.astype(int) - b.rgb).max(-1) > 30).sum() > 0.1 * a.mask.sum()  # different print


def test_scene_masks_and_depth():
    can, bowl = make_object("can"), make_object("bowl")
    Rs = [_rot_y(30.0), _rot_y(-20.0)]
    ts = [np.array([0.02, 0.0, 0.5]), np.array([-0.03, 0.0, 0.6])]
    sc = render_scene([can.mesh, bowl.mesh], Rs, ts, K128, 128, 128, light=HEADLIGHT)
    singles = [render(m, R, t, K128, 128, 128, light=HEADLIGHT)
               for m, R, t in zip([can.mesh, bowl.mesh], Rs, ts)]
    for i in range(2):
        assert (sc.masks[i] == singles[i].mask).all()  # full silhouettes ignore the other object
        assert not (sc.masks_visib[i] & ~sc.masks[i]).any()
        assert ((sc.label == i) == sc.masks_visib[i]).all()
    assert not (sc.masks_visib[0] & sc.masks_visib[1]).any()
    assert ((sc.masks_visib[0] | sc.masks_visib[1]) == sc.mask).all()
    both = singles[0].mask & singles[1].mask
    assert both.sum() > 20  # they overlap ...
    nearest = np.minimum(singles[0].depth, singles[1].depth)
    assert np.allclose(sc.depth[both], nearest[both])  # ... and the nearer surface wins
    assert sc.masks_visib[1].sum() < sc.masks[1].sum()  # the nearer can hides part of the bowl
    # A single-mesh scene is the same frame as render().
    one = render_scene([can.mesh], Rs[:1], ts[:1], K128, 128, 128, light=HEADLIGHT)
    assert (one.rgb == singles[0].rgb).all() and (one.depth == singles[0].depth).all()


def test_background_shows_where_empty():
    bg = np.full((128, 128, 3), 77, dtype=np.uint8)
    out = render(_square(), np.eye(3), [0, 0, 0.5], K128, 128, 128, background=bg, light=HEADLIGHT)
    assert (out.rgb[~out.mask] == 77).all() and (out.rgb[out.mask] == [200, 100, 50]).all()


def test_random_light_is_seeded():
    m = make_object("mug").mesh
    R = _rot_y(30.0)
    a = render(m, R, [0, 0, 0.5], K128, 128, 128, seed=1)
    assert (a.rgb == render(m, R, [0, 0, 0.5], K128, 128, 128, seed=1).rgb).all()
    assert (a.rgb != render(m, R, [0, 0, 0.5], K128, 128, 128, seed=2).rgb).any()


def test_keypoint_visibility_front_back_and_outside():
    o = make_object("box")
    t = np.array([0.0, 0.0, 0.6])
    out = render(o.mesh, np.eye(3), t, K128, 128, 128)
    hx, hy, hz = o.mesh.extents / 2
    grid = np.array([[x, y] for x in (-0.5, 0.0, 0.5) for y in (-0.5, 0.0, 0.5)]) * [hx, hy]
    front = np.concatenate([grid, np.full((9, 1), -hz)], 1) + t  # the face towards the camera
    back = np.concatenate([grid, np.full((9, 1), hz)], 1) + t
    assert keypoint_visibility(front, out.depth, K128).all()
    assert not keypoint_visibility(back, out.depth, K128).any()
    odd = np.array([[5.0, 0.0, 0.6], [0.0, 0.0, -0.6]])  # outside the image; behind the camera
    assert not keypoint_visibility(odd, out.depth, K128).any()


@pytest.mark.parametrize("batch", BATCH_SHAPES)
def test_keypoint_visibility_batch_shapes(batch):
    depth = np.full((8, 8), 1.0, dtype=np.float32)
    K = np.array([[10.0, 0, 3.5], [0, 10.0, 3.5], [0, 0, 1]])
    pts = torch.zeros(*batch, 3, dtype=torch.float64)
    pts[..., 2] = 1.0
    vis = keypoint_visibility(pts, depth, K)
    assert vis.shape == batch and vis.dtype == torch.bool and bool(vis.all())
    pts[..., 2] = 1.5  # behind the surface
    assert not bool(keypoint_visibility(pts, depth, K).any())


def test_errors_name_the_argument():
    sq = _square()
    with pytest.raises(ValueError, match="K"):
        render(sq, np.eye(3), [0, 0, 0.5], [[100, 0, 64], [0, 100, 64], [0, 1, 1]], 128, 128)
    with pytest.raises(ShapeError, match="R"):
        render(sq, np.eye(4), [0, 0, 0.5], K128, 128, 128)
    with pytest.raises(ShapeError, match="t"):
        render(sq, np.eye(3), [0, 0.5], K128, 128, 128)
    with pytest.raises(ValueError, match="width"):
        render(sq, np.eye(3), [0, 0, 0.5], K128, 0, 128)
    with pytest.raises(ValueError, match="ambient"):
        render(sq, np.eye(3), [0, 0, 0.5], K128, 128, 128, ambient=2.0)
    with pytest.raises(ValueError, match="light"):
        render(sq, np.eye(3), [0, 0, 0.5], K128, 128, 128, light=[0, 0, 0])
    with pytest.raises(ValueError, match="background"):
        render(sq, np.eye(3), [0, 0, 0.5], K128, 128, 128, background=np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(TypeError, match="mesh"):
        render("mesh", np.eye(3), [0, 0, 0.5], K128, 128, 128)
    with pytest.raises(ValueError, match="pose"):
        render(sq, np.eye(3), [0, 0, np.nan], K128, 128, 128)
    with pytest.raises(ValueError, match="depth"):
        keypoint_visibility(np.zeros((2, 3)), np.zeros(5), K128)
