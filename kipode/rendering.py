"""A small CPU renderer: a vectorised z-buffer rasteriser in numpy.

The scheme, all in whole-array numpy operations (no Python loop over faces or pixels):

1. Move the vertices to the camera frame (``X_cam = R X + t``), drop faces that touch the
   near plane and *back faces* (those whose outward normal points away from the camera,
   ``n . X_0 >= 0``; so meshes need outward winding), and project the rest with ``K``.
2. For every face, list the pixel centres (integer ``(u, v)``, OpenCV's convention) inside
   its screen bounding box, and keep those whose screen barycentrics are all non-negative.
3. Perspective-correct interpolation: ``1 / Z`` is linear in screen space, so the depth of a
   fragment is ``1 / sum_i(b_i / Z_i)`` and its attribute weights are ``(b_i / Z_i) * Z``.
4. Depth test by one sort: fragments sorted by ``pixel + normalised depth`` put each pixel's
   nearest fragment first.
5. Shade the winners: texture (bilinear, from a mip level chosen per face), face or vertex
   colours, times Lambertian light ``ambient + (1 - ambient) * max(0, n . l)`` with corner
   normals that follow the vertex normals except across creases sharper than 45 degrees.

Several meshes render into one frame with :func:`render_scene`, which also reports each
object's full silhouette (``masks``, occlusion ignored) and its visible part (``masks_visib``),
as BOP's ``mask/`` and ``mask_visib/`` need. :func:`keypoint_visibility` reads the depth buffer.

Units: metres; ``depth`` is the camera-frame ``Z`` (0 where no surface is seen).

Example:
    >>> import numpy as np
    >>> from kipode.objects import make_object
    >>> K = np.array([[200.0, 0, 63.5], [0, 200.0, 63.5], [0, 0, 1]])
    >>> out = render(make_object("can").mesh, np.eye(3), [0, 0, 0.5], K, 128, 128)
    >>> out.rgb.shape, out.rgb.dtype, out.mask.dtype, out.depth.dtype
    ((128, 128, 3), dtype('uint8'), dtype('bool'), dtype('float32'))
    >>> bool(out.mask[64, 64]), float(out.depth[0, 0])
    (True, 0.0)
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import cv2
import numpy as np
import torch
import trimesh

from kipode._checks import as_tensor, check_shape

__all__ = ["Render", "SceneRender", "render", "render_scene", "keypoint_visibility", "random_light"]

_NEAR = 1e-3  # metres: faces with a vertex closer than this to the camera plane are dropped
_CREASE_COS = np.cos(np.deg2rad(45.0))
_DEFAULT_LIGHT = np.array([0.3, -0.6, -1.0]) / np.linalg.norm([0.3, -0.6, -1.0])
_GREY = np.array([0.7, 0.7, 0.7], dtype=np.float32)


@dataclass
class Render:
    """A rendered frame. Also readable as a dict: ``out["rgb"]``.

    Attributes:
        rgb: ``(H, W, 3)`` uint8 colours.
        depth: ``(H, W)`` float32 camera-frame Z in metres, 0 where empty.
        mask: ``(H, W)`` bool, True where a surface is seen.
    """

    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray

    def __getitem__(self, key: str):
        return getattr(self, key)

    def keys(self):
        return [k for k in self.__dataclass_fields__]


@dataclass
class SceneRender(Render):
    """A frame of several meshes (see :func:`render_scene`).

    Attributes:
        label: ``(H, W)`` int16 index of the mesh seen at each pixel, -1 for background.
        masks: ``(n, H, W)`` bool full silhouette of each mesh, ignoring the others (BOP ``mask``).
        masks_visib: ``(n, H, W)`` bool visible part of each mesh (BOP ``mask_visib``).
    """

    label: np.ndarray = None
    masks: np.ndarray = None
    masks_visib: np.ndarray = None


class _Prepared:
    """A mesh's arrays in the layout the rasteriser wants (cached per mesh)."""

    def __init__(self, mesh: trimesh.Trimesh):
        if not isinstance(mesh, trimesh.Trimesh):
            raise TypeError(f"mesh: expected a trimesh.Trimesh, got {type(mesh).__name__}")
        self.V = np.asarray(mesh.vertices, dtype=np.float64)
        self.F = np.asarray(mesh.faces, dtype=np.int64)
        if len(self.F) == 0:
            raise ValueError("mesh: has no faces")
        if not np.isfinite(self.V).all():
            raise ValueError("mesh: vertex coordinates contain NaN or infinity")
        fn = np.asarray(mesh.face_normals, dtype=np.float64)  # (F, 3)
        vn = np.asarray(mesh.vertex_normals, dtype=np.float64)[self.F]  # (F, 3, 3)
        # Corner normals: smooth, except across creases (then the face's own normal).
        sharp = (vn * fn[:, None]).sum(-1) < _CREASE_COS
        self.corner_normals = np.where(sharp[..., None], fn[:, None], vn)
        self.mode = "none"
        visual = mesh.visual
        kind = getattr(visual, "kind", None)
        if kind == "texture":
            image = _texture_image(visual)
            uv = getattr(visual, "uv", None)
            if image is not None and uv is not None and len(uv) == len(self.V):
                self.mode = "texture"
                self.uv = np.asarray(uv, dtype=np.float64)
                self.mips = _mip_pyramid(image)
            else:
                self.mode = "face"
                colour = _material_colour(visual)
                self.face_colours = np.tile(colour, (len(self.F), 1))
        elif kind == "face":
            self.mode = "face"
            self.face_colours = np.asarray(visual.face_colors, dtype=np.float32)[:, :3] / 255.0
        elif kind == "vertex":
            self.mode = "vertex"
            self.vertex_colours = np.asarray(visual.vertex_colors, dtype=np.float32)[:, :3] / 255.0


def _texture_image(visual) -> np.ndarray | None:
    material = getattr(visual, "material", None)
    image = None
    for attr in ("image", "baseColorTexture"):
        image = getattr(material, attr, None)
        if image is not None:
            break
    if image is None:
        return None
    arr = np.asarray(image.convert("RGB") if hasattr(image, "convert") else image)
    if arr.ndim == 2:
        arr = np.repeat(arr[..., None], 3, axis=2)
    return arr[..., :3].astype(np.float32) / 255.0


def _material_colour(visual) -> np.ndarray:
    material = getattr(visual, "material", None)
    for attr in ("main_color", "baseColorFactor", "diffuse"):
        c = getattr(material, attr, None)
        if c is not None:
            c = np.asarray(c, dtype=np.float32).reshape(-1)[:3]
            return c / 255.0 if c.max() > 1.0 else c
    return _GREY


def _mip_pyramid(image: np.ndarray) -> list[np.ndarray]:
    mips = [image]
    while min(mips[-1].shape[:2]) >= 8:
        mips.append(cv2.resize(mips[-1], (mips[-1].shape[1] // 2, mips[-1].shape[0] // 2),
                               interpolation=cv2.INTER_AREA))
    return mips


_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _prepare(mesh) -> _Prepared:
    try:
        key = (hash(mesh), hash(mesh.visual))
    except Exception:  # an unhashable visual: do not cache
        return _Prepared(mesh)
    hit = _CACHE.get(mesh)
    if hit is not None and hit[0] == key:
        return hit[1]
    prep = _Prepared(mesh)
    _CACHE[mesh] = (key, prep)
    return prep


def _sample_bilinear(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear look-up at continuous pixel coordinates (pixel centres at integers), clamped."""
    H, W = image.shape[:2]
    x = np.clip(x, 0, W - 1)
    y = np.clip(y, 0, H - 1)
    x0 = np.minimum(np.floor(x).astype(np.int64), W - 2 if W > 1 else 0)
    y0 = np.minimum(np.floor(y).astype(np.int64), H - 2 if H > 1 else 0)
    x1 = np.minimum(x0 + 1, W - 1)
    y1 = np.minimum(y0 + 1, H - 1)
    fx = (x - x0)[:, None]
    fy = (y - y0)[:, None]
    top = image[y0, x0] * (1 - fx) + image[y0, x1] * fx
    bot = image[y1, x0] * (1 - fx) + image[y1, x1] * fx
    return top * (1 - fy) + bot * fy


def _as_pose(R, t, name_R: str = "R", name_t: str = "t") -> tuple[np.ndarray, np.ndarray]:
    R = as_tensor(R, name_R, dtype=torch.float64)
    t = as_tensor(t, name_t, dtype=torch.float64)
    check_shape(R, (3, 3), name_R)
    check_shape(t, (3,), name_t)
    R, t = R.numpy(), t.numpy()
    if not (np.isfinite(R).all() and np.isfinite(t).all()):
        raise ValueError(f"{name_R}, {name_t}: the pose must be finite")
    return R, t


def _as_K(K) -> np.ndarray:
    K = as_tensor(K, "K", dtype=torch.float64)
    check_shape(K, (3, 3), "K")
    K = K.numpy()
    if not np.isfinite(K).all() or not np.allclose(K[2], [0, 0, 1]) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError("K: must be a finite pinhole matrix with last row (0, 0, 1) and positive fx, fy")
    return K


def random_light(rng: np.random.Generator, max_angle_deg: float = 60.0) -> np.ndarray:
    """A random unit light direction in the camera frame (towards the light), within
    ``max_angle_deg`` of the direction back to the camera (``-z``)."""
    cos_max = np.cos(np.deg2rad(max_angle_deg))
    cz = rng.uniform(cos_max, 1.0)
    phi = rng.uniform(0, 2 * np.pi)
    s = np.sqrt(1 - cz * cz)
    return np.array([s * np.cos(phi), s * np.sin(phi), -cz])


def _rasterise(items, K: np.ndarray, width: int, height: int):
    """Rasterise ``items`` = [(prepared, R, t)] into one frame.

    Returns (win_pix, win_item, win_face, win_bary, win_z, frag_pix, frag_item) where win_* are the
    nearest fragment of each covered pixel and frag_* every fragment (for the full silhouettes).
    """
    tris, owners, faces = [], [], []
    for k, (prep, R, t) in enumerate(items):
        Vc = prep.V @ R.T + t  # (V, 3) camera frame
        P = Vc[prep.F]  # (F, 3, 3)
        keep = (P[..., 2] > _NEAR).all(1)
        n = np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0])
        keep &= (n * P[:, 0]).sum(1) < 0  # front faces only
        idx = np.nonzero(keep)[0]
        tris.append(P[idx])
        owners.append(np.full(len(idx), k, dtype=np.int64))
        faces.append(idx)
    P = np.concatenate(tris)  # (F, 3, 3)
    owner = np.concatenate(owners)
    face = np.concatenate(faces)
    z = P[..., 2]  # (F, 3)
    uvw = P @ K.T
    x = uvw[..., 0] / uvw[..., 2]
    y = uvw[..., 1] / uvw[..., 2]
    # Screen barycentrics as affine functions of the pixel centre: b1 = a1 x + c1 y + d1, etc.
    area = (x[:, 1] - x[:, 0]) * (y[:, 2] - y[:, 0]) - (x[:, 2] - x[:, 0]) * (y[:, 1] - y[:, 0])
    xmin = np.clip(np.ceil(x.min(1)), 0, width - 1).astype(np.int64)
    xmax = np.clip(np.floor(x.max(1)), 0, width - 1).astype(np.int64)
    ymin = np.clip(np.ceil(y.min(1)), 0, height - 1).astype(np.int64)
    ymax = np.clip(np.floor(y.max(1)), 0, height - 1).astype(np.int64)
    ok = (np.abs(area) > 1e-12) & (x.max(1) >= 0) & (x.min(1) <= width - 1) \
        & (y.max(1) >= 0) & (y.min(1) <= height - 1) & (xmax >= xmin) & (ymax >= ymin)
    sel = np.nonzero(ok)[0]
    P, owner, face, z, x, y, area = P[sel], owner[sel], face[sel], z[sel], x[sel], y[sel], area[sel]
    xmin, xmax, ymin, ymax = xmin[sel], xmax[sel], ymin[sel], ymax[sel]
    bw = xmax - xmin + 1
    counts = bw * (ymax - ymin + 1)
    total = int(counts.sum())
    empty = np.zeros(0, dtype=np.int64)
    if total == 0:
        return empty, empty, empty, np.zeros((0, 3)), np.zeros(0), empty, empty
    fid = np.repeat(np.arange(len(counts)), counts)  # (M,) which face each candidate belongs to
    start = np.cumsum(counts) - counts
    local = np.arange(total) - start[fid]
    px = xmin[fid] + local % bw[fid]
    py = ymin[fid] + local // bw[fid]
    inv = 1.0 / area
    a1 = (y[:, 2] - y[:, 0]) * inv
    c1 = -(x[:, 2] - x[:, 0]) * inv
    a2 = -(y[:, 1] - y[:, 0]) * inv
    c2 = (x[:, 1] - x[:, 0]) * inv
    dx = px - x[fid, 0]
    dy = py - y[fid, 0]
    b1 = a1[fid] * dx + c1[fid] * dy
    b2 = a2[fid] * dx + c2[fid] * dy
    b0 = 1.0 - b1 - b2
    eps = -1e-9  # pixels exactly on a shared edge go to both faces; the depth test picks one
    inside = (b0 >= eps) & (b1 >= eps) & (b2 >= eps)
    fid, px, py = fid[inside], px[inside], py[inside]
    b = np.stack([b0[inside], b1[inside], b2[inside]], axis=1)  # (M, 3) screen barycentrics
    w = b / z[fid]  # perspective correction: 1/Z is linear in screen space
    s = w.sum(1)
    zf = 1.0 / s
    bary = w * zf[:, None]
    pix = py * width + px
    # Depth test by one sort: key = pixel index + depth scaled into [0, 0.5).
    zlo, zhi = zf.min(), zf.max()
    key = pix + 0.5 * (zf - zlo) / (zhi - zlo + 1e-12)
    order = np.argsort(key, kind="stable")
    ps = pix[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = ps[1:] != ps[:-1]
    win = order[first]
    return pix[win], owner[fid[win]], face[fid[win]], bary[win], zf[win], pix, owner[fid]


def _shade(prep: _Prepared, R, face, bary, P_cam, light, ambient, K, t) -> np.ndarray:
    """Colours (M, 3) in [0, 1] of the winning fragments of one mesh."""
    if prep.mode == "texture":
        uv = (prep.uv[prep.F[face]] * bary[..., None]).sum(1)  # (M, 2)
        colour = np.empty((len(face), 3), dtype=np.float64)
        level = _mip_levels(prep, R, t, K, face)
        for lv in np.unique(level):
            m = level == lv
            img = prep.mips[lv]
            Ht, Wt = img.shape[:2]
            colour[m] = _sample_bilinear(img, uv[m, 0] * Wt - 0.5, (1.0 - uv[m, 1]) * Ht - 0.5)
    elif prep.mode == "face":
        colour = prep.face_colours[face].astype(np.float64)
    elif prep.mode == "vertex":
        colour = (prep.vertex_colours[prep.F[face]] * bary[..., None]).sum(1)
    else:
        colour = np.tile(_GREY.astype(np.float64), (len(face), 1))
    n = (prep.corner_normals[face] * bary[..., None]).sum(1) @ R.T  # (M, 3) camera frame
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    # Normals face the camera (interpolated normals at silhouettes may tip slightly away).
    flip = (n * P_cam).sum(1) > 0
    n[flip] *= -1
    lam = np.maximum((n * light).sum(1), 0.0)
    return colour * (ambient + (1.0 - ambient) * lam)[:, None]


def _cross2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]


def _mip_levels(prep: _Prepared, R, t, K, face) -> np.ndarray:
    """Per fragment, the mip level of its face: log2 of texels per screen pixel."""
    uniq, inv = np.unique(face, return_inverse=True)
    F = prep.F[uniq]
    P = (prep.V[F] @ R.T + t)  # (U, 3, 3)
    uvw = P @ K.T
    xy = uvw[..., :2] / uvw[..., 2:3]
    scr = np.abs(_cross2(xy[:, 1] - xy[:, 0], xy[:, 2] - xy[:, 0])) / 2
    H0, W0 = prep.mips[0].shape[:2]
    uv = prep.uv[F] * np.array([W0, H0])
    tex = np.abs(_cross2(uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0])) / 2
    ratio = np.sqrt(tex / np.maximum(scr, 1e-12))
    level = np.clip(np.floor(np.log2(np.maximum(ratio, 1.0))), 0, len(prep.mips) - 1).astype(np.int64)
    return level[inv]


def render_scene(meshes, Rs, ts, K, width: int, height: int, *, background=None, light=None,
                 ambient: float = 0.35, seed=None) -> SceneRender:
    """Render several meshes into one frame, with each one's full and visible mask.

    Args:
        meshes: a list of ``trimesh.Trimesh`` (metres, outward winding).
        Rs: their rotations ``cam_R_obj``, ``(n, 3, 3)`` or a list of ``(3, 3)``.
        ts: their translations ``cam_t_obj`` in metres, ``(n, 3)``.
        K: ``(3, 3)`` intrinsics (OpenCV convention, pixel centres at integers).
        width, height: image size in pixels.
        background: optional ``(H, W, 3)`` uint8 image behind the meshes (default black).
        light: unit direction towards the light in the camera frame, ``(3,)``; ``None`` takes a
            fixed light from the upper right, or a random one (see :func:`random_light`) when
            ``seed`` is given.
        ambient: the share of light that does not depend on the surface's orientation, in [0, 1].
        seed: seed of the random light (used only when ``light`` is ``None``).

    Returns:
        a :class:`SceneRender` (``rgb``, ``depth``, ``mask``, ``label``, ``masks``, ``masks_visib``).
    """
    meshes = list(meshes)
    if len(meshes) == 0:
        raise ValueError("meshes: need at least one mesh")
    Rs = [Rs[i] for i in range(len(Rs))]
    ts = [ts[i] for i in range(len(ts))]
    if len(Rs) != len(meshes) or len(ts) != len(meshes):
        raise ValueError(f"Rs, ts: need one pose per mesh ({len(meshes)}), got {len(Rs)} and {len(ts)}")
    if not (isinstance(width, int | np.integer) and isinstance(height, int | np.integer)
            and width > 0 and height > 0):
        raise ValueError(f"width, height: must be positive ints, got {width!r}, {height!r}")
    if not 0.0 <= float(ambient) <= 1.0:
        raise ValueError(f"ambient: must lie in [0, 1], got {ambient!r}")
    K = _as_K(K)
    poses = [_as_pose(R, t, f"Rs[{i}]", f"ts[{i}]") for i, (R, t) in enumerate(zip(Rs, ts))]
    if light is None:
        light = random_light(np.random.default_rng(seed)) if seed is not None else _DEFAULT_LIGHT
    light = np.asarray(light, dtype=np.float64).reshape(-1)
    if light.shape != (3,) or not np.isfinite(light).all() or np.linalg.norm(light) == 0:
        raise ValueError(f"light: must be a non-zero finite 3-vector, got {light!r}")
    light = light / np.linalg.norm(light)
    preps = [_prepare(m) for m in meshes]
    items = [(p, R, t) for p, (R, t) in zip(preps, poses)]
    pix, item, face, bary, zf, frag_pix, frag_item = _rasterise(items, K, int(width), int(height))

    n_pix = width * height
    if background is None:
        rgb = np.zeros((n_pix, 3), dtype=np.uint8)
    else:
        bg = np.asarray(background)
        if bg.shape != (height, width, 3) or bg.dtype != np.uint8:
            raise ValueError(f"background: expected a ({height}, {width}, 3) uint8 image, "
                             f"got {bg.shape} {bg.dtype}")
        rgb = bg.reshape(-1, 3).copy()
    depth = np.zeros(n_pix, dtype=np.float32)
    label = np.full(n_pix, -1, dtype=np.int16)
    depth[pix] = zf
    label[pix] = item
    Kinv = np.linalg.inv(K)
    for k, (prep, R, t) in enumerate(items):
        m = item == k
        if not m.any():
            continue
        p = pix[m]
        ray = np.stack([p % width, p // width, np.ones(len(p))], axis=1) @ Kinv.T
        P_cam = ray * zf[m, None]
        colour = _shade(prep, R, face[m], bary[m], P_cam, light, float(ambient), K, t)
        rgb[p] = np.clip(colour * 255.0 + 0.5, 0, 255).astype(np.uint8)
    masks = np.zeros((len(meshes), n_pix), dtype=bool)
    masks[frag_item, frag_pix] = True
    masks_visib = label[None] == np.arange(len(meshes), dtype=np.int16)[:, None]
    shape = (height, width)
    return SceneRender(
        rgb=rgb.reshape(height, width, 3),
        depth=depth.reshape(shape), mask=(label >= 0).reshape(shape), label=label.reshape(shape),
        masks=masks.reshape(len(meshes), *shape), masks_visib=masks_visib.reshape(len(meshes), *shape))


def render(mesh, R, t, K, width: int, height: int, *, light=None, ambient: float = 0.35,
           seed=None, background=None) -> Render:
    """Render one mesh at pose ``(R, t)`` with a pinhole camera ``K``.

    Args:
        mesh: a ``trimesh.Trimesh`` in metres with outward winding; its texture, face colours
            or vertex colours are used (grey when it has none).
        R: rotation ``cam_R_obj``, ``(3, 3)``.
        t: translation ``cam_t_obj`` in metres, ``(3,)``.
        K: ``(3, 3)`` intrinsics.
        width, height: image size in pixels.
        light, ambient, seed, background: as in :func:`render_scene`.

    Returns:
        a :class:`Render` with ``rgb`` (H, W, 3) uint8, ``depth`` (H, W) float32 metres (0 where
        empty) and ``mask`` (H, W) bool.
    """
    out = render_scene([mesh], [R], [t], K, width, height, background=background, light=light,
                       ambient=ambient, seed=seed)
    return Render(rgb=out.rgb, depth=out.depth, mask=out.mask)


def keypoint_visibility(points_cam, depth, K, *, tol: float = 0.01) -> torch.Tensor:
    """Which camera-frame points are seen, judged from a depth buffer.

    A point is visible when it projects inside the image, lies in front of the camera, and no
    rendered surface at its pixel (or, at silhouette edges, at one of the 8 neighbours) is
    more than ``tol`` metres in front of it.

    Args:
        points_cam: points in the camera frame, metres, ``(*, 3)``.
        depth: ``(H, W)`` depth buffer in metres, 0 where empty (as :func:`render` returns).
        K: ``(3, 3)`` intrinsics of the depth buffer.
        tol: depth tolerance in metres.

    Returns:
        bool tensor of shape ``(*,)``.
    """
    pts = as_tensor(points_cam, "points_cam", dtype=torch.float64)
    check_shape(pts, ("*", 3), "points_cam")
    D = np.asarray(depth.numpy() if isinstance(depth, torch.Tensor) else depth, dtype=np.float64)
    if D.ndim != 2:
        raise ValueError(f"depth: expected shape (H, W), got {D.shape}")
    Km = _as_K(K)
    batch = pts.shape[:-1]
    P = pts.reshape(-1, 3).numpy()
    H, W = D.shape
    vis = np.zeros(len(P), dtype=bool)
    front = P[:, 2] > _NEAR
    uvw = P[front] @ Km.T
    u = np.round(uvw[:, 0] / uvw[:, 2]).astype(np.int64)
    v = np.round(uvw[:, 1] / uvw[:, 2]).astype(np.int64)
    z = P[front, 2]
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    uc, vc = np.clip(u, 0, W - 1), np.clip(v, 0, H - 1)
    d0 = D[vc, uc]
    # Judge by the point's own pixel; only where that pixel is empty (a point on the silhouette's
    # rim rounds to a pixel just outside it) look at the 8 neighbours.
    near = np.zeros(len(u), dtype=bool)
    for du in (-1, 0, 1):
        for dv in (-1, 0, 1):
            d = D[np.clip(v + dv, 0, H - 1), np.clip(u + du, 0, W - 1)]
            near |= (d > 0) & (z - d <= tol)
    ok = inside & np.where(d0 > 0, z - d0 <= tol, near)
    vis[np.nonzero(front)[0]] = ok
    return torch.from_numpy(vis).reshape(batch)
