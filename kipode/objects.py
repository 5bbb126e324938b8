"""Procedural objects with exact symmetries, their BOP ``models_info``, and user meshes.

Each object of the small library shows one phenomenon the paper discusses (Fig. 1):

======  ==========================================================  ====================
name    what it teaches                                             symmetry
======  ==========================================================  ====================
box     a printed box (like the YCB sugar box): one pose only       none (texture breaks it)
clamp   a flat clamp with an exact 180 degree symmetry (YCB clamp)   2 rotations about z
can     a can with one small tab (like T-LESS object 1)              none, but nearly continuous
bowl    a bowl: continuous symmetry about its axis                   continuous about z
mug     a mug: symmetric except its handle                           none (handle breaks it)
======  ==========================================================  ====================

Symmetries hold *by construction*: a symmetric object is built from one part plus its
transformed copies, and its colours are functions of quantities the symmetry keeps (the
height and radius of a surface of revolution, the part a face belongs to). So a render at
pose ``T @ S`` equals the render at ``T`` for each symmetry ``S`` of :meth:`ObjectModel.symmetries`,
up to float rounding at silhouette edges. Surfaces of revolution come from
``trimesh.creation.revolve`` with ``sections`` steps, so a continuously symmetric object is
*exactly* invariant under rotations by multiples of ``2 pi / sections`` about its axis.

Meshes are in metres, centred on their bounding box (BOP's convention), with outward
winding (the renderer culls back faces). ``models_info`` follows the BOP format: millimetres,
``symmetries_discrete`` as flattened row-major 4 x 4 matrices (identity excluded), and
``symmetries_continuous`` as ``{"axis": [...], "offset": [mm]}`` entries.

Example:
    >>> box = make_object("box")
    >>> box.name, box.obj_id, round(box.models_info["diameter"], 1)
    ('box', 1, 200.0)
    >>> [len(make_object(n).symmetries()) for n in OBJECT_NAMES]
    [1, 2, 1, 64, 1]
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import trimesh
from PIL import Image, ImageDraw, ImageFont

__all__ = [
    "OBJECT_NAMES",
    "ObjectModel",
    "make_object",
    "default_objects",
    "procedural_names",
    "load_mesh",
    "load_bop_objects",
    "BOP_OBJECT_NAMES",
    "models_info_from_mesh",
    "box_texture_atlas",
]

OBJECT_NAMES = ["box", "clamp", "can", "bowl", "mug"]

# Number of angular steps of every surface of revolution (the discrete symmetry group of a
# "continuously" symmetric mesh is then the rotations by multiples of 2 pi / SECTIONS).
SECTIONS = 64


@dataclass
class ObjectModel:
    """A rigid object: its mesh in metres, its BOP id and ``models_info``, its symmetries.

    Attributes:
        name: the object's name (one of :data:`OBJECT_NAMES` for procedural objects).
        obj_id: BOP object id, 1-based.
        mesh: a ``trimesh.Trimesh`` in metres with face/vertex colours or a texture.
        models_info: BOP dict (millimetres): ``diameter``, ``min_x``, ``size_x``, ...,
            ``symmetries_discrete`` (flattened 4 x 4), ``symmetries_continuous``.
        discrete: the discrete symmetries as ``(S, 3, 3)`` rotations, identity first.
        continuous_axes: unit axes of continuous symmetries through the origin, ``(A, 3)``.
        sections: angular steps of the tessellation about a continuous axis.
    """

    name: str
    obj_id: int
    mesh: trimesh.Trimesh
    models_info: dict
    discrete: np.ndarray = field(default_factory=lambda: np.eye(3)[None])
    continuous_axes: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    sections: int = SECTIONS

    def symmetries(self, n_continuous: int | None = None) -> torch.Tensor:
        """The object's symmetry rotations, identity first.

        Args:
            n_continuous: for a continuous symmetry, the number of rotations about its axis
                to list (default: ``sections``, the angles at which the tessellated mesh is
                exactly invariant).

        Returns:
            ``(S, 3, 3)`` float64 rotations ``S`` with ``mesh`` invariant under ``X -> S X``.
        """
        rots = [np.asarray(self.discrete, dtype=np.float64)]
        if len(self.continuous_axes):
            n = self.sections if n_continuous is None else int(n_continuous)
            if n < 1:
                raise ValueError(f"n_continuous: must be a positive int, got {n_continuous!r}")
            for axis in self.continuous_axes:
                angles = 2 * np.pi * np.arange(1, n) / n
                rots.append(np.stack([_axis_angle(axis, a) for a in angles]).reshape(-1, 3, 3))
        return torch.from_numpy(np.concatenate(rots, axis=0))

    def __repr__(self) -> str:
        return (f"ObjectModel(name={self.name!r}, obj_id={self.obj_id}, faces={len(self.mesh.faces)}, "
                f"diameter={self.models_info['diameter']:.1f} mm)")


# ----------------------------------------------------------------------------- helpers


def _axis_angle(axis, angle: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    x, y, z = axis
    c, s = math.cos(angle), math.sin(angle)
    C = 1 - c
    return np.array([[c + x * x * C, x * y * C - z * s, x * z * C + y * s],
                     [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
                     [z * x * C - y * s, z * y * C + x * s, c + z * z * C]])


def _rgba(colour) -> np.ndarray:
    c = np.asarray(colour, dtype=np.float64)
    if c.max() <= 1.0:
        c = c * 255
    c = np.round(c).astype(np.uint8)
    return np.concatenate([c, [255]]) if c.shape[-1] == 3 else c


def _with_face_colours(mesh: trimesh.Trimesh, colours: np.ndarray) -> trimesh.Trimesh:
    mesh.visual = trimesh.visual.ColorVisuals(mesh=mesh, face_colors=np.asarray(colours, dtype=np.uint8))
    return mesh


def _outward(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _concat(parts: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    """Concatenate face-coloured parts, keeping each part's face colours."""
    vertices, faces, colours, offset = [], [], [], 0
    for p in parts:
        vertices.append(np.asarray(p.vertices))
        faces.append(np.asarray(p.faces) + offset)
        colours.append(np.asarray(p.visual.face_colors))
        offset += len(p.vertices)
    mesh = trimesh.Trimesh(np.concatenate(vertices), np.concatenate(faces), process=False)
    return _with_face_colours(mesh, np.concatenate(colours))


def _coloured_box(extents, centre, colour) -> trimesh.Trimesh:
    box = trimesh.creation.box(extents=extents)
    box.apply_translation(centre)
    return _with_face_colours(_outward(box), np.tile(_rgba(colour), (len(box.faces), 1)))


def _revolve(profile, colours, sections: int = SECTIONS) -> trimesh.Trimesh:
    """A closed surface of revolution about z from a (radius, height) profile that starts and ends
    on the axis; face colours by profile segment (``colours[i]`` for segment ``i``)."""
    profile = np.asarray(profile, dtype=np.float64)
    mesh = trimesh.creation.revolve(profile, sections=sections)
    mesh = _outward(mesh)
    # Colour each face by the profile segment its centroid lies on (a rotation-invariant label).
    c = mesh.triangles_center
    rz = np.stack([np.hypot(c[:, 0], c[:, 1]), c[:, 2]], axis=1)  # (F, 2)
    a, b = profile[:-1], profile[1:]  # (S, 2)
    ab = b - a
    w = np.clip(((rz[:, None] - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-18), 0, 1)  # (F, S)
    d = np.linalg.norm(rz[:, None] - (a + w[..., None] * ab), axis=-1)
    seg = d.argmin(1)
    table = np.stack([_rgba(col) for col in colours])
    if len(table) != len(ab):
        raise ValueError(f"colours: need one colour per profile segment ({len(ab)}), got {len(table)}")
    return _with_face_colours(mesh, table[seg])


def _centre(mesh: trimesh.Trimesh) -> np.ndarray:
    """Translate the mesh so its bounding box is centred on the origin; returns the shift."""
    shift = -mesh.bounds.mean(axis=0)
    mesh.apply_translation(shift)
    return shift


def models_info_from_mesh(mesh: trimesh.Trimesh, discrete=None, continuous_axes=None) -> dict:
    """The BOP ``models_info`` entry of a mesh in metres (values in millimetres).

    Args:
        mesh: the object's mesh, metres.
        discrete: ``(S, 3, 3)`` symmetry rotations (identity is left out of the output).
        continuous_axes: ``(A, 3)`` axes of continuous symmetry through the origin.

    Returns:
        dict with ``diameter`` (largest vertex distance), ``min_x/y/z``, ``size_x/y/z``,
        ``symmetries_discrete`` (list of 16 floats, row-major 4 x 4, mm) and
        ``symmetries_continuous`` (list of ``{"axis", "offset"}``), as bop_toolkit writes them.
    """
    v = np.asarray(mesh.vertices, dtype=np.float64) * 1000.0
    try:  # the diameter is reached between two convex hull vertices
        hull = np.asarray(mesh.convex_hull.vertices, dtype=np.float64) * 1000.0
    except Exception:  # degenerate (flat) meshes have no hull: use all vertices
        hull = v
    d = np.sqrt(((hull[:, None] - hull[None]) ** 2).sum(-1)).max()
    lo, hi = v.min(0), v.max(0)
    info = {"diameter": float(d),
            "min_x": float(lo[0]), "min_y": float(lo[1]), "min_z": float(lo[2]),
            "size_x": float(hi[0] - lo[0]), "size_y": float(hi[1] - lo[1]), "size_z": float(hi[2] - lo[2])}
    sym_d = []
    if discrete is not None:
        for S in np.asarray(discrete, dtype=np.float64):
            if np.allclose(S, np.eye(3)):
                continue
            T = np.eye(4)
            T[:3, :3] = S
            sym_d.append([float(x) for x in T.reshape(-1)])
    if sym_d:
        info["symmetries_discrete"] = sym_d
    if continuous_axes is not None and len(continuous_axes):
        info["symmetries_continuous"] = [{"axis": [float(x) for x in a], "offset": [0.0, 0.0, 0.0]}
                                         for a in np.asarray(continuous_axes, dtype=np.float64)]
    return info


# ----------------------------------------------------------------------------- the objects


_BOX_MM = (89.0, 175.0, 38.0)  # YCB sugar box, x (width) by y (height) by z (depth)
_PX_PER_MM = 3


def _font(size: int):
    return ImageFont.load_default(size=size)


@functools.cache
def box_texture_atlas() -> tuple[np.ndarray, dict]:
    """The box's printed texture atlas: words, stripes and marks, one cell per face.

    Returns:
        ``(image, cells)``: ``image`` (H, W, 3) uint8 and ``cells`` mapping a face name
        (``"+z"``, ``"-z"``, ``"+x"``, ``"-x"``, ``"+y"``, ``"-y"``) to its ``(x0, y0, x1, y1)``
        pixel rectangle in the atlas.
    """
    w, h, d = (int(round(s * _PX_PER_MM)) for s in _BOX_MM)  # 267, 525, 114
    # Layout: front (+z) | right (+x) | back (-z) | left (-x) in one row; top and bottom below.
    cells = {"+z": (0, 0, w, h), "+x": (w, 0, w + d, h), "-z": (w + d, 0, 2 * w + d, h),
             "-x": (2 * w + d, 0, 2 * w + 2 * d, h), "+y": (0, h, w, h + d), "-y": (w, h, 2 * w, h + d)}
    W, H = 2 * w + 2 * d, h + d
    img = Image.new("RGB", (W, H), (245, 240, 225))
    dr = ImageDraw.Draw(img)

    def text(cell, xy, s, size, fill, anchor="mm"):
        x0, y0 = cells[cell][:2]
        dr.text((x0 + xy[0], y0 + xy[1]), s, font=_font(size), fill=fill, anchor=anchor)

    # Front: a blue top band with the brand, a big red word, a yellow disc off-centre, a barcode-ish mark.
    x0, y0, x1, y1 = cells["+z"]
    dr.rectangle((x0, y0, x1, y0 + 120), fill=(20, 60, 160))
    text("+z", (w // 2, 60), "KIPODE", 52, (255, 255, 255))
    text("+z", (w // 2, 200), "SUGAR", 64, (200, 20, 30))
    dr.ellipse((x0 + 30, y0 + 260, x0 + 150, y0 + 380), fill=(250, 200, 20), outline=(120, 60, 0), width=6)
    text("+z", (90, 320), "1kg", 34, (120, 60, 0))
    dr.polygon([(x0 + 180, y0 + 300), (x0 + 250, y0 + 340), (x0 + 180, y0 + 380)], fill=(30, 140, 60))
    dr.rectangle((x0, y1 - 70, x1, y1), fill=(200, 20, 30))
    text("+z", (w // 2, h - 35), "pure cane", 34, (255, 255, 255))
    # Back: green band, text lines, barcode.
    x0, y0, x1, y1 = cells["-z"]
    dr.rectangle((x0, y0, x1, y0 + 60), fill=(30, 140, 60))
    text("-z", (w // 2, 30), "NUTRITION", 36, (255, 255, 255))
    for i in range(9):
        dr.rectangle((x0 + 25, y0 + 90 + 28 * i, x0 + 25 + (60 + 17 * (i * 7 % 10)), y0 + 104 + 28 * i),
                     fill=(60, 60, 60))
    for i in range(30):
        xx = x0 + 40 + 6 * i
        dr.rectangle((xx, y1 - 130, xx + (1 + i % 3), y1 - 40), fill=(0, 0, 0))
    text("-z", (w // 2, h - 20), "0 12345 67890", 22, (0, 0, 0))
    # Sides: vertical words and stripes, different colours on each side.
    for cell, col, word in (("+x", (20, 60, 160), "SWEET"), ("-x", (200, 20, 30), "FRESH")):
        x0, y0, x1, y1 = cells[cell]
        dr.rectangle((x0, y0, x1, y0 + 40), fill=col)
        side = Image.new("RGB", (h - 120, d), (245, 240, 225))
        ImageDraw.Draw(side).text(((h - 120) // 2, d // 2), word, font=_font(60), fill=col, anchor="mm")
        img.paste(side.rotate(90, expand=True), (x0, y0 + 80))
    # Top and bottom: an arrow on top, a grey grid at the bottom.
    x0, y0, x1, y1 = cells["+y"]
    dr.rectangle((x0, y0, x1, y1), fill=(250, 200, 20))
    dr.polygon([(x0 + 40, y0 + 57), (x0 + 160, y0 + 20), (x0 + 160, y0 + 94)], fill=(20, 60, 160))
    text("+y", (210, d // 2), "OPEN", 30, (20, 60, 160))
    x0, y0, x1, y1 = cells["-y"]
    dr.rectangle((x0, y0, x1, y1), fill=(170, 170, 170))
    for i in range(0, w, 30):
        dr.line((x0 + i, y0, x0 + i, y1), fill=(90, 90, 90), width=3)
    text("-y", (w // 2, d // 2), "BOTTOM", 30, (0, 0, 0))
    return np.asarray(img), cells


def _make_box() -> tuple[trimesh.Trimesh, np.ndarray, np.ndarray]:
    image, cells = box_texture_atlas()
    H, W = image.shape[:2]
    hx, hy, hz = (s / 2000.0 for s in _BOX_MM)
    # Per face: an origin corner and two edge vectors (u to the right, v up as seen from outside).
    faces_def = {
        "+z": ((-hx, -hy, hz), (2 * hx, 0, 0), (0, 2 * hy, 0)),
        "-z": ((hx, -hy, -hz), (-2 * hx, 0, 0), (0, 2 * hy, 0)),
        "+x": ((hx, -hy, hz), (0, 0, -2 * hz), (0, 2 * hy, 0)),
        "-x": ((-hx, -hy, -hz), (0, 0, 2 * hz), (0, 2 * hy, 0)),
        "+y": ((-hx, hy, hz), (2 * hx, 0, 0), (0, 0, -2 * hz)),
        "-y": ((-hx, -hy, -hz), (2 * hx, 0, 0), (0, 0, 2 * hz)),
    }
    verts, uvs, tris = [], [], []
    for name, (o, eu, ev) in faces_def.items():
        o, eu, ev = (np.asarray(a, dtype=np.float64) for a in (o, eu, ev))
        x0, y0, x1, y1 = cells[name]
        base = len(verts)
        for a, b in ((0, 0), (1, 0), (1, 1), (0, 1)):
            verts.append(o + a * eu + b * ev)
            # Image row y0 is the top of the cell (v up on the face means up in the picture);
            # uv has its origin at the bottom-left of the image (OpenGL / trimesh convention).
            px, py = x0 + a * (x1 - x0), y1 - b * (y1 - y0)
            uvs.append((px / W, 1.0 - py / H))
        tris += [(base, base + 1, base + 2), (base, base + 2, base + 3)]
    mesh = trimesh.Trimesh(np.array(verts), np.array(tris), process=False)
    mesh = _outward(mesh)
    material = trimesh.visual.material.SimpleMaterial(image=Image.fromarray(image))
    mesh.visual = trimesh.visual.TextureVisuals(uv=np.array(uvs), material=material)
    return mesh, np.eye(3)[None], np.zeros((0, 3))


def _make_clamp() -> tuple[trimesh.Trimesh, np.ndarray, np.ndarray]:
    # One half: a handle bar and a jaw; the other half is the half rotated by 180 degrees about z.
    orange, black, grey = (235, 120, 20), (35, 35, 35), (150, 150, 160)
    half = [
        _coloured_box((0.095, 0.022, 0.020), (0.0425, 0.018, 0.0), orange),   # handle bar
        _coloured_box((0.030, 0.050, 0.026), (0.080, -0.012, 0.0), black),   # jaw block
        _coloured_box((0.030, 0.012, 0.012), (0.020, 0.034, 0.0), black),    # grip pad
    ]
    R = _axis_angle((0, 0, 1), np.pi)
    R = np.round(R)  # exact 180 degrees: (x, y, z) -> (-x, -y, z)
    copy = []
    for p in half:
        q = p.copy()
        q.vertices = np.asarray(p.vertices) @ R.T
        copy.append(_with_face_colours(q, np.asarray(p.visual.face_colors)))
    pivot = trimesh.creation.cylinder(radius=0.012, height=0.034, sections=32)
    pivot = _with_face_colours(_outward(pivot), np.tile(_rgba(grey), (len(pivot.faces), 1)))
    mesh = _concat(half + copy + [pivot])
    return mesh, np.stack([np.eye(3), R]), np.zeros((0, 3))


def _make_can() -> tuple[trimesh.Trimesh, np.ndarray, np.ndarray]:
    r, h = 0.033, 0.101
    metal, red, white = (185, 185, 195), (180, 30, 35), (240, 240, 235)
    profile = [(0, 0), (r - 0.004, 0), (r - 0.002, 0.002), (r, 0.004), (r, 0.012), (r, 0.030),
               (r, 0.070), (r, 0.089), (r, h - 0.004), (r - 0.002, h - 0.002), (r - 0.004, h), (0, h)]
    colours = [metal, metal, metal, metal, red, white, red, metal, metal, metal, metal]
    body = _revolve(profile, colours)
    # The one small feature: a tab on the side, in the label's colour (visible mostly by its shading).
    tab = _coloured_box((0.006, 0.010, 0.016), (r + 0.0015, 0.0, 0.050), red)
    mesh = _concat([body, tab])
    return mesh, np.eye(3)[None], np.zeros((0, 3))


def _make_bowl() -> tuple[trimesh.Trimesh, np.ndarray, np.ndarray]:
    blue, cream, rim = (40, 90, 170), (235, 225, 200), (200, 60, 40)
    profile = [(0, 0), (0.030, 0), (0.032, 0.006), (0.045, 0.018), (0.060, 0.034), (0.072, 0.050),
               (0.078, 0.060), (0.075, 0.063), (0.070, 0.058), (0.058, 0.042), (0.042, 0.024),
               (0.026, 0.012), (0, 0.009)]
    colours = [blue, blue, blue, blue, blue, blue, rim, rim, cream, cream, cream, cream]
    mesh = _revolve(profile, colours)
    return mesh, np.eye(3)[None], np.array([[0.0, 0.0, 1.0]])


def _tube(points: np.ndarray, radius: float, sections: int = 16) -> trimesh.Trimesh:
    """An open tube of circular cross-section along a polyline (ends left open)."""
    n = len(points)
    tang = np.gradient(points, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    ref = np.array([0.0, 1.0, 0.0])
    b1 = np.cross(tang, ref)
    b1 /= np.linalg.norm(b1, axis=1, keepdims=True)
    b2 = np.cross(tang, b1)
    ang = 2 * np.pi * np.arange(sections) / sections
    ring = np.cos(ang)[None, :, None] * b1[:, None] + np.sin(ang)[None, :, None] * b2[:, None]  # (n, s, 3)
    verts = (points[:, None] + radius * ring).reshape(-1, 3)
    i = np.arange(n - 1)[:, None]
    j = np.arange(sections)[None]
    a, b = i * sections + j, i * sections + (j + 1) % sections
    c, d = a + sections, b + sections
    faces = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    mesh = trimesh.Trimesh(verts, faces, process=False)
    # Outward winding: the face normal must point away from the tube's axis.
    centre = np.repeat(points[:-1], sections, axis=0)
    centre = np.concatenate([centre, centre])
    if ((mesh.triangles_center - centre) * mesh.face_normals).sum() < 0:
        mesh.invert()
    return mesh


def _make_mug() -> tuple[trimesh.Trimesh, np.ndarray, np.ndarray]:
    green, white, band = (40, 130, 90), (240, 240, 235), (240, 200, 40)
    ro, ri, h = 0.040, 0.035, 0.095
    profile = [(0, 0), (ro - 0.003, 0), (ro, 0.003), (ro, 0.060), (ro, 0.070), (ro, h), (ri, h),
               (ri, 0.008), (0, 0.008)]
    colours = [green, green, green, band, green, white, white, white]
    body = _revolve(profile, colours)
    ang = np.linspace(-np.pi / 2, np.pi / 2, 25)
    rh = 0.025
    arc = np.stack([ro + rh * np.cos(ang), np.zeros_like(ang), 0.048 + rh * np.sin(ang)], axis=1)
    arc[0, 0] = arc[-1, 0] = ro - 0.002  # the ends sink into the wall
    handle = _tube(arc, 0.0045)
    handle = _with_face_colours(handle, np.tile(_rgba(green), (len(handle.faces), 1)))
    mesh = _concat([body, handle])
    return mesh, np.eye(3)[None], np.zeros((0, 3))


_BUILDERS = {"box": _make_box, "clamp": _make_clamp, "can": _make_can, "bowl": _make_bowl, "mug": _make_mug}


def make_object(name: str) -> ObjectModel:
    """Build one of the procedural objects by name.

    Args:
        name: one of :data:`OBJECT_NAMES` (``"box"``, ``"clamp"``, ``"can"``, ``"bowl"``, ``"mug"``).

    Returns:
        an :class:`ObjectModel` whose ``obj_id`` is its 1-based position in :data:`OBJECT_NAMES`,
        with its mesh centred on its bounding box, in metres.

    Example:
        >>> make_object("clamp").symmetries().shape
        torch.Size([2, 3, 3])
    """
    if name not in _BUILDERS:
        raise ValueError(f"name: unknown object {name!r}. Available names: {OBJECT_NAMES}")
    return _build(name)


@functools.cache
def _build_cached(name: str) -> tuple:
    mesh, discrete, axes = _BUILDERS[name]()
    shift = _centre(mesh)
    # A symmetry axis must pass through the new origin: true for ours (they lie on z, and
    # the shift of a surface of revolution about z is along z only).
    if len(axes) and np.linalg.norm(np.cross(axes, shift)) > 1e-9:
        raise RuntimeError(f"object {name!r}: centring moved the symmetry axis")
    info = models_info_from_mesh(mesh, discrete, axes)
    return mesh, discrete, axes, info


def _build(name: str) -> ObjectModel:
    mesh, discrete, axes, info = _build_cached(name)
    return ObjectModel(name=name, obj_id=OBJECT_NAMES.index(name) + 1, mesh=mesh.copy(),
                       models_info=dict(info), discrete=discrete.copy(), continuous_axes=axes.copy())


def default_objects() -> list[ObjectModel]:
    """All procedural objects, in the order of :data:`OBJECT_NAMES` (obj_id 1, 2, ...)."""
    return [make_object(n) for n in OBJECT_NAMES]


def load_mesh(path, units: str = "auto") -> trimesh.Trimesh:
    """Load a user's mesh (PLY, OBJ, ...; textured or vertex-coloured) in metres.

    Args:
        path: the mesh file. A textured OBJ needs its ``.mtl`` and image beside it; a textured
            BOP PLY names its image in a ``comment TextureFile`` header line.
        units: ``"m"``, ``"mm"`` or ``"auto"``: ``"auto"`` takes millimetres when the mesh's
            largest extent exceeds 3 (no hand-held object is 3 m long) and metres otherwise.

    Returns:
        a ``trimesh.Trimesh`` in metres (scenes are merged into one mesh).

    Raises:
        FileNotFoundError: if ``path`` does not exist. ValueError: unreadable or empty meshes,
        bad ``units``.
    """
    path = Path(path)
    if units not in ("auto", "m", "mm"):
        raise ValueError(f"units: must be 'auto', 'm' or 'mm', got {units!r}")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: mesh file not found")
    try:
        loaded = trimesh.load(path, process=False)
    except Exception as err:  # trimesh raises many kinds of errors for a malformed file
        raise ValueError(f"{path}: could not read the mesh ({type(err).__name__}: {err})") from err
    if isinstance(loaded, trimesh.Scene):
        geoms = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
        if not geoms:
            raise ValueError(f"{path}: holds no triangle mesh")
        loaded = geoms[0] if len(geoms) == 1 else trimesh.util.concatenate(geoms)
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise ValueError(f"{path}: holds no triangles (got {type(loaded).__name__})")
    mesh = loaded
    if not np.isfinite(np.asarray(mesh.vertices)).all():
        raise ValueError(f"{path}: vertex coordinates contain NaN or infinity")
    scale = 1.0
    if units == "mm" or (units == "auto" and float(mesh.extents.max()) > 3.0):
        scale = 1e-3
    if scale != 1.0:
        mesh.apply_scale(scale)
    return mesh


#: Object names of well-known BOP datasets, by the dataset folder's name (BOP files carry ids only).
BOP_OBJECT_NAMES: dict[str, dict[int, str]] = {
    "lm": {1: "ape", 2: "benchvise", 3: "bowl", 4: "camera", 5: "can", 6: "cat", 7: "cup", 8: "driller",
           9: "duck", 10: "eggbox", 11: "glue", 12: "holepuncher", 13: "iron", 14: "lamp", 15: "phone"},
}
BOP_OBJECT_NAMES["lmo"] = {i: BOP_OBJECT_NAMES["lm"][i] for i in (1, 5, 6, 8, 9, 10, 11, 12)}


def _bop_symmetries(info: dict, where: str) -> tuple[np.ndarray, np.ndarray]:
    """``(discrete (S, 3, 3) identity first, continuous axes (A, 3))`` from a ``models_info`` entry.

    BOP stores a discrete symmetry as a row-major 4 x 4 ``[R | t]`` (t in mm); the rotation is what
    the pose distribution sees (``R_true @ S`` looks like ``R_true``), so only ``R`` is kept, as the
    nearest rotation (the files round it). ``t`` is the offset of an axis that misses the model's
    origin (under 1 mm for LM-O's eggbox and glue).
    """
    from kipode.so3 import project_to_so3  # here: procedural objects never need it

    rots = [np.eye(3)]
    for k, flat in enumerate(info.get("symmetries_discrete", [])):
        T = np.asarray(flat, dtype=np.float64).reshape(-1)
        if T.size != 16:
            raise ValueError(f"{where}: symmetries_discrete[{k}] must hold 16 numbers (a 4 x 4 matrix)")
        R = T.reshape(4, 4)[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-2) or np.linalg.det(R) <= 0:
            raise ValueError(f"{where}: symmetries_discrete[{k}] is not a rotation")
        rots.append(project_to_so3(R).numpy())  # stored with a few digits, like the poses
    axes = []
    for k, entry in enumerate(info.get("symmetries_continuous", [])):
        a = np.asarray(entry.get("axis", []), dtype=np.float64).reshape(-1) if isinstance(entry, dict) else []
        if len(a) != 3 or not np.linalg.norm(a) > 0:
            raise ValueError(f"{where}: symmetries_continuous[{k}] needs a non-zero 'axis' of 3 numbers")
        axes.append(a / np.linalg.norm(a))
    return np.stack(rots), np.asarray(axes, dtype=np.float64).reshape(-1, 3)


def load_bop_objects(models_dir, *, names: dict[int, str] | None = None, obj_ids=None) -> list[ObjectModel]:
    """A BOP dataset's own objects: meshes, diameters, symmetries and names.

    Reads ``models_info.json`` and ``obj_XXXXXX.ply`` (millimetres, vertex colours or a texture)
    from a BOP ``models/`` folder; the meshes are returned in metres, as the dataset placed them
    (BOP's poses refer to the model's own frame, so nothing is re-centred).

    Args:
        models_dir: the dataset's ``models/`` folder (or ``models_cad/``, ...).
        names: obj_id -> name. Default: the folder's ``kipode_objects.json`` (kipode's writer puts
            one there), else :data:`BOP_OBJECT_NAMES` of the dataset when the folder above
            ``models_dir`` is named like a known dataset (``lmo``, ``lm``), else ``obj_XXXXXX``.
        obj_ids: load only these objects (default: every entry of ``models_info.json``).

    Returns:
        ``ObjectModel`` objects sorted by obj_id, with ``discrete`` and ``continuous_axes`` from
        ``symmetries_discrete`` / ``symmetries_continuous``.

    Raises:
        FileNotFoundError: no ``models_info.json`` or a missing mesh, naming the file.
        ValueError: a malformed ``models_info.json`` entry, or ``obj_ids`` it does not list.
    """
    folder = Path(models_dir)
    info_path = folder / "models_info.json"
    if not info_path.is_file():
        raise FileNotFoundError(f"{info_path}: not found; a BOP models folder holds models_info.json and "
                                "obj_XXXXXX.ply files")
    from kipode.data.bop_io import read_json  # here: kipode.data's package imports this module

    raw = read_json(info_path)
    if not isinstance(raw, dict) or not all(str(k).isdigit() and isinstance(v, dict) for k, v in raw.items()):
        raise ValueError(f"{info_path}: expected a JSON object mapping obj_id to a dict")
    infos = {int(k): v for k, v in raw.items()}
    ids = sorted(infos) if obj_ids is None else sorted(int(i) for i in obj_ids)
    unknown = sorted(set(ids) - set(infos))
    if unknown:
        raise ValueError(f"obj_ids: {unknown} are not in {info_path}; available: {sorted(infos)}")
    if names is None and (folder / "kipode_objects.json").is_file():  # written beside kipode's models
        names = {int(k): str(v) for k, v in read_json(folder / "kipode_objects.json").items()}
    if names is None:
        names = BOP_OBJECT_NAMES.get(folder.resolve().parent.name.lower(), {})
    out = []
    for i in ids:
        where = f"{info_path} entry {i}"
        if "diameter" not in infos[i]:
            raise ValueError(f"{where}: missing 'diameter' (mm)")
        discrete, axes = _bop_symmetries(infos[i], where)
        mesh = load_mesh(folder / f"obj_{i:06d}.ply", units="mm")
        out.append(ObjectModel(name=str(names.get(i, f"obj_{i:06d}")), obj_id=i, mesh=mesh,
                               models_info=dict(infos[i]), discrete=discrete, continuous_axes=axes))
    return out


def procedural_names() -> dict[int, str]:
    """obj_id -> name of kipode's procedural objects (an object's id is its 1-based position).

    Example:
        >>> procedural_names()
        {1: 'box', 2: 'clamp', 3: 'can', 4: 'bowl', 5: 'mug'}
    """
    return {i + 1: name for i, name in enumerate(OBJECT_NAMES)}
