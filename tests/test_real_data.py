"""Real data: the LM-O slice in ``../shared/bop/lmo`` (or ``$KIPODE_BOP_ROOT``), read in place.

Skipped, with what to download, when no LM-O is at hand (``kipode.data.bop.lmo_root``)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from kipode.data.bop import LMO_DOWNLOAD, BopDataset, dataset_objects, lmo_root
from kipode.keypoints import object_keypoints

LMO = lmo_root()
pytestmark = pytest.mark.skipif(LMO is None, reason=f"no LM-O dataset here; download {LMO_DOWNLOAD}")
LMO_NAMES = {1: "ape", 5: "can", 6: "cat", 8: "driller", 9: "duck", 10: "eggbox", 11: "glue",
             12: "holepuncher"}


def test_the_reader_loads_every_real_instance_as_a_rotation():
    every = BopDataset(LMO, split="test", max_occlusion=None)
    assert len(every) == 314 and every.obj_ids == sorted(LMO_NAMES)
    R = np.stack([r.R for r in every])
    assert np.abs(R @ R.transpose(0, 2, 1) - np.eye(3)).max() < 1e-6
    assert np.abs(np.linalg.det(R) - 1).max() < 1e-6
    assert all(0.3 < r.t[2] < 1.6 for r in every)  # metres; LM-O's objects lie 0.35 to 1.5 m away
    filtered = BopDataset(LMO, split="test")  # the paper's filter: at most 95 % occluded, seen at all
    assert 0 < len(filtered) < len(every)
    assert all(r.visib_fract >= 0.05 and r.px_count_visib > 0 for r in filtered)
    assert every[0].mask is None and every[0].rgb.shape == (480, 640, 3)  # no masks in the slice


def test_the_dataset_brings_its_own_objects():
    objects = dataset_objects(LMO)
    assert {o.obj_id: o.name for o in objects} == LMO_NAMES
    sym = {o.name: o.symmetries().shape[0] for o in objects}
    assert sym["eggbox"] == 2 and sym["glue"] == 2 and sym["ape"] == 1
    for S in (o.symmetries() for o in objects):
        torch.testing.assert_close(S @ S.transpose(-1, -2), torch.eye(3, dtype=S.dtype).expand_as(S))
    kp = object_keypoints(objects)
    for o in objects:
        assert kp[o.obj_id].shape == (16, 3)
        extent = np.asarray(o.mesh.extents)  # metres: the models are in mm on disk
        assert 0.05 < extent.max() < 0.3 and np.abs(kp[o.obj_id].numpy()).max() <= extent.max()


def test_the_oracle_on_real_crops_beats_uniform_for_every_object(tmp_path, capsys):
    from kipode.cli import main

    out = tmp_path / "lmo.json"
    rc = main(["evaluate", "--dataset", str(LMO), "--oracle", "1", "--images-per-object", "2",
               "--recursion", "1", "--translation-steps", "3", "--json", str(out), "--no-progress"])
    assert rc == 0
    js = json.loads(out.read_text())
    assert set(js["objects"]) == set(LMO_NAMES.values())
    assert all(o["mean_ll"] > js["uniform_ll"] for o in js["objects"].values())


def test_a_model_of_other_objects_is_refused_by_name(capsys):
    from kipode.cli import main

    rc = main(["evaluate", "--dataset", str(LMO), "--images-per-object", "1", "--recursion", "0",
               "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "[6, 8, 9, 10, 11, 12] are not among them" in err and "{1: 'ape', 5: 'can'}" in err
