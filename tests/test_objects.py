"""Tests of kipode.objects: the procedural objects, their symmetries, models_info and load_mesh."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree

from kipode.objects import OBJECT_NAMES, ObjectModel, default_objects, load_mesh, make_object

OBJECTS = {o.name: o for o in default_objects()}


def _face_keys(mesh: trimesh.Trimesh, vertices: np.ndarray) -> np.ndarray:
    """Per face: centroid (rounded to 1 micrometre) and colour, as rows (to compare face sets)."""
    c = vertices[np.asarray(mesh.faces)].mean(1)
    if mesh.visual.kind == "face":
        col = np.asarray(mesh.visual.face_colors, dtype=np.float64)[:, :3]
    else:
        col = np.zeros((len(mesh.faces), 3))
    return np.concatenate([np.round(c * 1e6), col], axis=1)


def test_names_ids_and_order():
    objs = default_objects()
    assert [o.name for o in objs] == OBJECT_NAMES
    assert [o.obj_id for o in objs] == list(range(1, len(OBJECT_NAMES) + 1))
    assert all(isinstance(o, ObjectModel) and isinstance(o.mesh, trimesh.Trimesh) for o in objs)


def test_unknown_name_lists_the_names():
    with pytest.raises(ValueError, match="Available names"):
        make_object("teapot")


def test_make_object_returns_independent_copies():
    a, b = make_object("can"), make_object("can")
    a.mesh.apply_translation([1.0, 0, 0])
    assert np.allclose(b.mesh.bounds.mean(0), 0, atol=1e-12)


@pytest.mark.parametrize("name", OBJECT_NAMES)
def test_mesh_is_closed_outward_and_ycb_sized(name):
    mesh = OBJECTS[name].mesh
    assert mesh.is_winding_consistent
    assert mesh.volume > 0  # outward winding (the renderer culls back faces)
    assert 0.05 <= mesh.extents.max() <= 0.21  # metres, YCB-like
    assert np.allclose(mesh.bounds.mean(0), 0, atol=1e-9)  # centred on its bounding box
    assert mesh.visual.kind in ("texture", "face", "vertex")


@pytest.mark.parametrize("name", OBJECT_NAMES)
def test_models_info_matches_the_mesh(name):
    o = OBJECTS[name]
    info = o.models_info
    v = np.asarray(o.mesh.vertices) * 1000.0
    # The diameter (from convex hull vertices) equals the brute-force largest vertex distance.
    brute = max(np.sqrt(((v[i:i + 256, None] - v[None]) ** 2).sum(-1)).max() for i in range(0, len(v), 256))
    assert info["diameter"] == pytest.approx(brute, rel=1e-9)
    for k, axis in enumerate("xyz"):
        assert info[f"min_{axis}"] == pytest.approx(v[:, k].min())
        assert info[f"size_{axis}"] == pytest.approx(v[:, k].max() - v[:, k].min())


@pytest.mark.parametrize("name", OBJECT_NAMES)
def test_symmetries_are_rotations_identity_first(name):
    S = OBJECTS[name].symmetries()
    assert S.dtype == torch.float64 and S.shape[1:] == (3, 3)
    assert torch.allclose(S[0], torch.eye(3, dtype=torch.float64))
    assert torch.allclose(S @ S.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand_as(S), atol=1e-12)
    assert torch.allclose(torch.linalg.det(S), torch.ones(len(S), dtype=torch.float64))


@pytest.mark.parametrize("name", OBJECT_NAMES)
def test_mesh_and_colours_invariant_under_symmetries(name):
    o = OBJECTS[name]
    V = np.asarray(o.mesh.vertices)
    keys = _face_keys(o.mesh, V)
    tree = cKDTree(keys)
    for S in o.symmetries().numpy():
        moved = V @ S.T
        d, _ = cKDTree(V).query(moved)
        assert d.max() < 1e-9  # vertex set maps onto itself
        dk, _ = tree.query(_face_keys(o.mesh, moved))
        assert dk.max() < 1.5  # every moved face lands on a face of the same colour (within rounding)


def test_expected_symmetry_groups():
    assert len(OBJECTS["clamp"].symmetries()) == 2
    assert len(OBJECTS["bowl"].symmetries()) == OBJECTS["bowl"].sections
    assert len(OBJECTS["bowl"].symmetries(n_continuous=8)) == 8
    for name in ("box", "can", "mug"):
        assert len(OBJECTS[name].symmetries()) == 1
    with pytest.raises(ValueError, match="n_continuous"):
        OBJECTS["bowl"].symmetries(n_continuous=0)


def test_models_info_symmetry_entries():
    clamp = OBJECTS["clamp"].models_info
    assert len(clamp["symmetries_discrete"]) == 1  # identity is left out, as in BOP
    T = np.array(clamp["symmetries_discrete"][0]).reshape(4, 4)
    assert np.allclose(T, np.diag([-1.0, -1.0, 1.0, 1.0]))  # 180 degrees about z, no offset (mm)
    bowl = OBJECTS["bowl"].models_info
    assert bowl["symmetries_continuous"] == [{"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]}]
    for name in ("box", "can", "mug"):
        info = OBJECTS[name].models_info
        assert "symmetries_discrete" not in info and "symmetries_continuous" not in info


def test_can_and_mug_are_only_nearly_symmetric():
    # A rotation by one tessellation step about z keeps the bowl but not the can (tab) or the mug (handle).
    step = 2 * np.pi / 64
    Rz = np.array([[np.cos(step), -np.sin(step), 0], [np.sin(step), np.cos(step), 0], [0, 0, 1]])
    for name, symmetric in (("bowl", True), ("can", False), ("mug", False)):
        V = np.asarray(OBJECTS[name].mesh.vertices)
        d, _ = cKDTree(V).query(V @ Rz.T)
        assert (d.max() < 1e-9) == symmetric, name
    # ...while most of the can is a surface of revolution about its body's axis (off the origin by
    # the centring on the bounding box, which the tab widens): 90 % of its vertices map onto vertices.
    V = np.asarray(OBJECTS["can"].mesh.vertices)
    bottom = V[V[:, 2] < V[:, 2].min() + 1e-9]
    axis = np.array([*bottom.mean(0)[:2], 0.0])
    d, _ = cKDTree(V).query((V - axis) @ Rz.T + axis)
    assert (d < 1e-9).mean() > 0.9


def test_box_has_a_texture_atlas():
    mesh = OBJECTS["box"].mesh
    assert mesh.visual.kind == "texture"
    assert mesh.visual.uv.shape == (len(mesh.vertices), 2)
    assert mesh.visual.uv.min() >= 0 and mesh.visual.uv.max() <= 1
    img = np.asarray(mesh.visual.material.image).astype(np.int64)
    packed = (img[..., 0] << 16) | (img[..., 1] << 8) | img[..., 2]
    assert len(np.unique(packed)) > 20  # printed, not plain


@pytest.mark.parametrize("units,scale", [("auto", 1e-3), ("mm", 1e-3), ("m", 1.0)])
def test_load_mesh_units(tmp_path, units, scale):
    mesh = OBJECTS["mug"].mesh.copy()
    mesh.apply_scale(1000.0)  # millimetres, as BOP stores models
    path = tmp_path / "mug.ply"
    mesh.export(path)
    loaded = load_mesh(path, units=units)
    assert np.allclose(loaded.extents, mesh.extents * scale, rtol=1e-5)


def test_load_mesh_auto_keeps_metres(tmp_path):
    path = tmp_path / "can.ply"
    OBJECTS["can"].mesh.export(path)
    assert np.allclose(load_mesh(path).extents, OBJECTS["can"].mesh.extents, rtol=1e-5)


def test_load_mesh_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothere.ply"):
        load_mesh(tmp_path / "nothere.ply")
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 10\n")
    with pytest.raises(ValueError, match="bad.ply"):
        load_mesh(bad)
    with pytest.raises(ValueError, match="units"):
        load_mesh(bad, units="cm")


def test_load_bop_objects_reads_meshes_symmetries_and_names(tmp_path):
    """A BOP models folder (here written by kipode's writer) comes back with its ids, names, sizes
    and symmetries; errors name the file."""
    import json

    from kipode.data.synthetic import write_models
    from kipode.objects import load_bop_objects

    folder = write_models(tmp_path, [make_object("clamp"), make_object("bowl")])
    objs = load_bop_objects(folder)
    assert [(o.obj_id, o.name) for o in objs] == [(2, "clamp"), (4, "bowl")]
    clamp, bowl = objs
    assert clamp.symmetries().shape == (2, 3, 3) and len(bowl.continuous_axes) == 1
    ref = make_object("clamp")
    np.testing.assert_allclose(clamp.mesh.bounds, ref.mesh.bounds, atol=1e-6)  # metres, as written in mm
    assert clamp.models_info["diameter"] == pytest.approx(ref.models_info["diameter"])
    assert [o.name for o in load_bop_objects(folder, names={2: "c"}, obj_ids=[2])] == ["c"]
    with pytest.raises(ValueError, match=r"obj_ids: \[7\] are not in"):
        load_bop_objects(folder, obj_ids=[7])
    info = json.loads((folder / "models_info.json").read_text())
    info["2"]["symmetries_discrete"] = [[2.0] + [0.0] * 15]
    (folder / "models_info.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match="entry 2: symmetries_discrete"):
        load_bop_objects(folder)
    with pytest.raises(FileNotFoundError, match="models_info.json"):
        load_bop_objects(tmp_path / "nowhere")
