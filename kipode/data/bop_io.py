"""Reading and writing BOP files, with checks that name the file and what is wrong.

The BOP format (bop_toolkit's ``docs/bop_datasets_format.md``): per scene folder
``{split}/{scene_id:06d}/`` the files ``scene_gt.json`` (per image id a list of
``{"cam_R_m2c": 9 floats row-major, "cam_t_m2c": 3 floats mm, "obj_id": int}``),
``scene_camera.json`` (``{"cam_K": 9 floats row-major, "depth_scale": float}``) and
``scene_gt_info.json`` (``bbox_obj``, ``bbox_visib`` as ``[x, y, w, h]`` pixels,
``px_count_all``, ``px_count_valid``, ``px_count_visib``, ``visib_fract``); images in ``rgb/``
(``.png`` or ``.jpg``), ``depth/`` (uint16 png, ``depth_scale`` mm per unit), ``mask/`` and
``mask_visib/`` (``{im_id:06d}_{gt_idx:06d}.png``); models as ``models/obj_{id:06d}.ply`` with
``models/models_info.json``. Files hold millimetres; kipode's API holds metres.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import trimesh

from kipode._io import atomic_path, atomic_write_bytes, atomic_write_text

__all__ = ["ROTATION_TOLERANCE", "read_json", "write_json_atomic", "parse_pose", "parse_camera",
           "parse_camera_pose", "write_ply", "read_image", "write_image"]


def read_json(path) -> dict | list:
    """Load a JSON file; a missing, truncated or malformed file raises an error naming it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: file not found")
    text = path.read_text(encoding="utf-8")
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        what = "truncated" if err.pos >= len(text.rstrip()) else "malformed"
        raise ValueError(f"{path}: {what} JSON at line {err.lineno} column {err.colno}: {err.msg}") from err


def write_json_atomic(path, data, indent: int | None = 2) -> None:
    """Write JSON to a temporary file beside ``path`` and rename it over ``path`` (never half-written)."""
    atomic_write_text(path, json.dumps(data, indent=indent))


def _numbers(value, n: int, where: str, key: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{where}: {key!r} must be a list of {n} numbers, got {value!r:.60}") from err
    if arr.size != n:
        raise ValueError(f"{where}: {key!r} must hold {n} numbers, got {arr.size}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{where}: {key!r} holds NaN or infinite values")
    return arr


#: The largest ``|R R^T - I|`` (any entry) accepted from an annotation. Real annotations are rounded
#: (LM-O reaches about 1e-2, det 1.014); a matrix further off is an error, not rounding.
ROTATION_TOLERANCE = 0.05


def _nearest_rotation(R: np.ndarray, where: str, key: str = "cam_R_m2c") -> np.ndarray:
    """The rotation nearest to an annotated ``R`` (3, 3) (SVD), after checking it is one up to rounding.

    Raises ValueError naming ``where`` when ``|R R^T - I|`` exceeds :data:`ROTATION_TOLERANCE` or
    ``det R <= 0`` (a reflection or a degenerate matrix).
    """
    from kipode.so3 import project_to_so3  # here: only the readers of poses load the rotation module

    err = float(np.abs(R @ R.T - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if err > ROTATION_TOLERANCE or det <= 0:
        raise ValueError(f"{where}: {key!r} is not a rotation matrix (max |R R^T - I| = {err:.3g}, "
                         f"allowed {ROTATION_TOLERANCE}; det = {det:.3g}, must be > 0)")
    return project_to_so3(R).numpy()


def parse_pose(entry: dict, where: str) -> tuple[np.ndarray, np.ndarray, int]:
    """``(R (3, 3), t (3,) metres, obj_id)`` from one ``scene_gt.json`` entry, checked.

    Real annotations are rounded to a few digits: ``R`` is returned as the nearest rotation
    (orthonormal to float precision); a matrix that is no rotation up to rounding is an error.

    Raises ValueError naming ``where`` for missing keys, a matrix that is not a rotation, or a
    translation that looks like metres (BOP files hold millimetres).
    """
    if not isinstance(entry, dict):
        raise ValueError(f"{where}: expected a dict with cam_R_m2c, cam_t_m2c, obj_id; "
                         f"got {type(entry).__name__}")
    for key in ("cam_R_m2c", "cam_t_m2c", "obj_id"):
        if key not in entry:
            raise ValueError(f"{where}: missing key {key!r}")
    R = _numbers(entry["cam_R_m2c"], 9, where, "cam_R_m2c").reshape(3, 3)
    t_mm = _numbers(entry["cam_t_m2c"], 3, where, "cam_t_m2c")
    R = _nearest_rotation(R, where)
    if np.linalg.norm(t_mm) < 10.0:
        raise ValueError(f"{where}: 'cam_t_m2c' = {t_mm.tolist()} is under 10 mm from the camera: BOP stores "
                         "millimetres, these values look like metres")
    obj_id = entry["obj_id"]
    if isinstance(obj_id, bool) or not isinstance(obj_id, int | np.integer) or obj_id < 1:
        raise ValueError(f"{where}: 'obj_id' must be a positive int, got {obj_id!r}")
    return R, t_mm / 1000.0, int(obj_id)


def parse_camera(entry: dict, where: str) -> tuple[np.ndarray, float | None]:
    """``(K (3, 3), depth_scale or None)`` from one ``scene_camera.json`` entry, checked."""
    if not isinstance(entry, dict) or "cam_K" not in entry:
        raise ValueError(f"{where}: missing key 'cam_K'")
    K = _numbers(entry["cam_K"], 9, where, "cam_K").reshape(3, 3)
    if not np.allclose(K[2], [0, 0, 1]) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"{where}: 'cam_K' is not a pinhole matrix (last row (0, 0, 1), fx, fy > 0)")
    scale = entry.get("depth_scale")
    return K, (float(scale) if scale is not None else None)


def parse_camera_pose(entry: dict, where: str) -> tuple[np.ndarray, np.ndarray] | None:
    """The camera's pose in the world from one ``scene_camera.json`` entry, or ``None`` when it has none.

    BOP's keys: ``cam_R_w2c`` (9 floats, row-major) and ``cam_t_w2c`` (3 floats, mm), the map
    ``x_cam = cam_R_w2c @ x_world + cam_t_w2c``. Both or neither must be present; the rotation is
    returned as the nearest rotation (rounded files), as :func:`parse_pose` does.

    Returns:
        ``(cam_R_world (3, 3), cam_t_world (3,) metres)`` float64, or ``None``.

    Raises:
        ValueError: naming ``where`` and the key: one key without the other, not 9 / 3 finite
            numbers, or a matrix that is no rotation up to rounding.
    """
    if not isinstance(entry, dict):
        raise ValueError(f"{where}: expected a dict with 'cam_K', got {type(entry).__name__}")
    has = [k in entry for k in ("cam_R_w2c", "cam_t_w2c")]
    if not any(has):
        return None
    if not all(has):
        missing = "cam_t_w2c" if has[0] else "cam_R_w2c"
        raise ValueError(f"{where}: has {'cam_R_w2c' if has[0] else 'cam_t_w2c'} but no {missing!r}; a "
                         "camera pose needs both (rotation row-major, translation in mm)")
    R = _numbers(entry["cam_R_w2c"], 9, where, "cam_R_w2c").reshape(3, 3)
    t_mm = _numbers(entry["cam_t_w2c"], 3, where, "cam_t_w2c")
    return _nearest_rotation(R, where, "cam_R_w2c"), t_mm / 1000.0


def read_image(path, *, flags: int = cv2.IMREAD_COLOR) -> np.ndarray:
    """Read an image (RGB order for colour images); a missing or unreadable file raises naming it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: image not found")
    img = cv2.imread(str(path), flags)
    if img is None:
        raise ValueError(f"{path}: could not decode the image (truncated or not an image)")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return img


def write_image(path, image: np.ndarray, *, jpg_quality: int = 95) -> None:
    """Write an RGB (H, W, 3) or single-channel image; the format follows the suffix."""
    path = Path(path)
    img = cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if image.ndim == 3 else image
    params = [cv2.IMWRITE_JPEG_QUALITY, jpg_quality] if path.suffix.lower() in (".jpg", ".jpeg") else []
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), img, params):
            raise OSError(f"{path}: could not write the image")


def write_ply(path, mesh: trimesh.Trimesh, *, scale: float = 1000.0) -> None:
    """Write a mesh as a binary BOP-style PLY (millimetres by default).

    Vertices carry ``x y z nx ny nz red green blue`` and, for textured meshes, ``texture_u
    texture_v`` with a ``comment TextureFile <name>.png`` header line (the texture is written
    beside the PLY). Face colours become vertex colours by giving every vertex one copy per
    colour of its faces, so colours stay crisp (bop_toolkit reads vertex colours only).
    """
    path = Path(path)
    V = np.asarray(mesh.vertices, dtype=np.float64)
    F = np.asarray(mesh.faces, dtype=np.int64)
    N = np.asarray(mesh.vertex_normals, dtype=np.float64)
    visual = mesh.visual
    kind = getattr(visual, "kind", None)
    uv, texture = None, None
    if kind == "texture":
        material = getattr(visual, "material", None)
        texture = getattr(material, "image", None) or getattr(material, "baseColorTexture", None)
        uv = np.asarray(visual.uv, dtype=np.float64) if visual.uv is not None else None
        colours = np.full((len(V), 3), 255, dtype=np.uint8)
    elif kind == "face":
        fc = np.asarray(visual.face_colors, dtype=np.uint8)[:, :3]
        # One vertex copy per (vertex, face colour) pair.
        corner_v = F.reshape(-1)
        corner_c = np.repeat(fc, 3, axis=0)
        key = np.concatenate([corner_v[:, None], corner_c.astype(np.int64)], axis=1)
        uniq, inv = np.unique(key, axis=0, return_inverse=True)
        V, N = V[uniq[:, 0]], N[uniq[:, 0]]
        colours = uniq[:, 1:].astype(np.uint8)
        F = inv.reshape(-1, 3)
    elif kind == "vertex":
        colours = np.asarray(visual.vertex_colors, dtype=np.uint8)[:, :3]
    else:
        colours = np.full((len(V), 3), 178, dtype=np.uint8)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"),
              ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if uv is not None:
        fields += [("texture_u", "<f4"), ("texture_v", "<f4")]
    vert = np.empty(len(V), dtype=fields)
    vert["x"], vert["y"], vert["z"] = (V * scale).T
    vert["nx"], vert["ny"], vert["nz"] = N.T
    vert["red"], vert["green"], vert["blue"] = colours.T
    if uv is not None:
        vert["texture_u"], vert["texture_v"] = uv.T
    face = np.empty(len(F), dtype=[("n", "u1"), ("v", "<i4", (3,))])
    face["n"] = 3
    face["v"] = F
    header = ["ply", "format binary_little_endian 1.0", "comment written by kipode"]
    if texture is not None:
        tex_name = path.stem + ".png"
        texture.convert("RGB").save(path.with_name(tex_name))
        header.append(f"comment TextureFile {tex_name}")
    header.append(f"element vertex {len(V)}")
    names = {"<f4": "float", "u1": "uchar"}
    header += [f"property {names[dt]} {name}" for name, dt in fields]
    header += [f"element face {len(F)}", "property list uchar int vertex_indices", "end_header"]
    atomic_write_bytes(path, ("\n".join(header) + "\n").encode("ascii") + vert.tobytes() + face.tobytes())
