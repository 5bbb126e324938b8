"""Tests of kipode.checkpoint: round trips, float16 storage, atomic writes, clear errors, and the runs
built on a checkpoint (fine-tuning, exporting)."""

from __future__ import annotations

import io
import json
import math
import os
from pathlib import Path

import pytest
import torch

import kipode.checkpoint as ck
from kipode.checkpoint import (
    CheckpointError,
    check_same_network,
    default_model_path,
    export_model,
    init_from_checkpoint,
    keypoints_from_meta,
    load_checkpoint,
    load_model,
    model_metadata,
    save_checkpoint,
)
from kipode.data.crops import target_entropy
from kipode.model import KeypointUNet


def _model(width=0.25, ids=(1, 3), n=4, seed=0):
    torch.manual_seed(seed)
    model = KeypointUNet(list(ids), n_keypoints=n, width=width)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.01 * torch.randn_like(p))
    return model.eval()


def _meta(model, **extra):
    kp = {i: torch.randn(model.n_keypoints, 3, dtype=torch.float64) * 0.05 for i in model.obj_ids}
    return model_metadata(model, kp, crop_size=32, names={1: "box", 3: "can"}, **extra), kp


def test_round_trip(tmp_path):
    model = _model()
    meta, kp = _meta(model, step=12, history={"train": [{"step": 1, "loss": 3.5}]})
    path = save_checkpoint(tmp_path / "sub" / "m.pt", model, meta)
    loaded, meta2 = load_model(path)
    assert not loaded.training and loaded.obj_ids == (1, 3) and loaded.width == 0.25
    assert meta2["step"] == 12 and meta2["crop_size"] == 32 and meta2["dtype"] == "float32"
    assert [o["name"] for o in meta2["objects"]] == ["box", "can"]
    for i, k in keypoints_from_meta(meta2).items():
        torch.testing.assert_close(k, kp[i].float())
    x = torch.rand(2, 3, 32, 32)
    with torch.no_grad():
        torch.testing.assert_close(loaded(x, [3, 1]), model(x, [3, 1]), rtol=0, atol=0)
    assert oct(os.stat(path).st_mode & 0o777) != oct(0o600)  # not left private by mkstemp
    assert [p.name for p in path.parent.iterdir()] == ["m.pt"]  # no temporary file left


def test_half_storage_is_smaller_and_close(tmp_path):
    model = _model()
    meta, _ = _meta(model)
    full = save_checkpoint(tmp_path / "f.pt", model, meta)
    half = save_checkpoint(tmp_path / "h.pt", model, meta, half=True)
    assert half.stat().st_size < 0.6 * full.stat().st_size
    loaded, meta2 = load_model(half)
    assert meta2["dtype"] == "float16"
    for (k, a), b in zip(model.state_dict().items(), loaded.state_dict().values()):
        assert b.dtype == a.dtype, k
        if a.is_floating_point():
            torch.testing.assert_close(b, a, atol=1e-3, rtol=1e-3)


def test_training_state_round_trip(tmp_path):
    model = _model()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    model(torch.rand(2, 3, 32, 32), [1, 3]).sum().backward()
    opt.step()
    meta, _ = _meta(model)
    path = save_checkpoint(tmp_path / "last.pt", model, meta,
                           training={"optimizer": opt.state_dict(), "rng": torch.get_rng_state(), "step": 1})
    tr = load_checkpoint(path)["training"]
    opt2 = torch.optim.AdamW(model.parameters(), lr=1e-3)
    opt2.load_state_dict(tr["optimizer"])
    s1, s2 = opt.state_dict()["state"], opt2.state_dict()["state"]
    assert all(torch.equal(s1[i]["exp_avg"], s2[i]["exp_avg"]) for i in s1)
    assert tr["step"] == 1 and torch.equal(tr["rng"], torch.get_rng_state())


def test_interrupted_save_keeps_the_old_file(tmp_path, monkeypatch):
    model = _model()
    meta, _ = _meta(model)
    path = save_checkpoint(tmp_path / "m.pt", model, meta)
    before = path.read_bytes()

    def broken_save(obj, f, *a, **k):
        Path(f).write_bytes(b"PK\x03\x04 half a file")  # save_checkpoint hands torch.save a temporary path
        raise OSError("disk full")

    monkeypatch.setattr(ck.torch, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(path, _model(seed=5), meta)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.pt"]


def test_truncated_and_corrupted_files(tmp_path):
    model = _model()
    meta, _ = _meta(model)
    good = save_checkpoint(tmp_path / "good.pt", model, meta).read_bytes()
    (tmp_path / "trunc.pt").write_bytes(good[: len(good) // 2])
    with pytest.raises(CheckpointError, match=r"trunc\.pt: cannot be read.*truncated"):
        load_model(tmp_path / "trunc.pt")
    (tmp_path / "noise.pt").write_bytes(os.urandom(4096))
    with pytest.raises(CheckpointError, match=r"noise\.pt"):
        load_checkpoint(tmp_path / "noise.pt")
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        load_model(tmp_path / "missing.pt")


def test_foreign_and_unsafe_files(tmp_path):
    model = _model()
    torch.save(model.state_dict(), tmp_path / "plain.pt")
    with pytest.raises(CheckpointError, match="not a kipode checkpoint"):
        load_model(tmp_path / "plain.pt")

    class Evil:
        def __reduce__(self):
            return (print, ("this must never run",))

    buf = io.BytesIO()
    torch.save({"format": ck.FORMAT, "x": Evil()}, buf)
    (tmp_path / "evil.pt").write_bytes(buf.getvalue())
    with pytest.raises(CheckpointError, match="not a safe torch file|cannot be read"):
        load_checkpoint(tmp_path / "evil.pt")


def test_mismatched_architecture(tmp_path):
    model = _model(width=0.25)
    meta, _ = _meta(model)
    meta["width"] = 0.5  # the tensors are of width 0.25
    save_checkpoint(tmp_path / "m.pt", model, meta)
    with pytest.raises(CheckpointError, match=r"m\.pt: the tensors do not match.*width=0.5"):
        load_model(tmp_path / "m.pt")
    meta2, _ = _meta(model)
    meta2["keypoints"].pop("3")
    save_checkpoint(tmp_path / "k.pt", model, meta2)
    with pytest.raises(CheckpointError, match=r"no 4 keypoints for objects \[3\]"):
        load_model(tmp_path / "k.pt")


def test_non_finite_weights_are_refused(tmp_path):
    model = _model()
    with torch.no_grad():
        model.head.bias[0] = float("nan")
    meta, _ = _meta(model)
    save_checkpoint(tmp_path / "nan.pt", model, meta)
    with pytest.raises(CheckpointError, match="head.bias holds NaN"):
        load_model(tmp_path / "nan.pt")


def test_bad_metadata_on_save(tmp_path):
    model = _model()
    with pytest.raises(ValueError, match=r"meta: missing keys \['crop_size', 'width', 'keypoints'"):
        save_checkpoint(tmp_path / "m.pt", model, {"objects": []})
    meta, _ = _meta(model)
    with pytest.raises(ValueError, match="JSON"):
        save_checkpoint(tmp_path / "m.pt", model, dict(meta, loss=float("nan")))
    with pytest.raises(ValueError, match=r"keypoints\[1\]: expected shape \(4, 3\)"):
        model_metadata(model, {1: torch.zeros(5, 3), 3: torch.zeros(4, 3)}, crop_size=32)
    assert not (tmp_path / "m.pt").exists()


def test_default_model_path(tmp_path, monkeypatch):
    monkeypatch.delenv("KIPODE_DEFAULT_MODEL", raising=False)
    repo = Path(ck.__file__).resolve().parents[1]
    assert default_model_path() == repo / "data" / "models" / "default.pt"
    model = _model()
    meta, _ = _meta(model)
    path = save_checkpoint(tmp_path / "mine.pt", model, meta)
    monkeypatch.setenv("KIPODE_DEFAULT_MODEL", str(path))
    loaded, meta2 = load_model()
    assert loaded.obj_ids == model.obj_ids and meta2["crop_size"] == 32
    monkeypatch.setenv("KIPODE_DEFAULT_MODEL", str(tmp_path / "absent.pt"))
    with pytest.raises(FileNotFoundError, match="python -m kipode train"):
        load_model()


def test_shipped_model_loads_when_present(monkeypatch):
    monkeypatch.delenv("KIPODE_DEFAULT_MODEL", raising=False)
    path = default_model_path()
    if not path.is_file():
        pytest.skip(f"no shipped model at {path} yet")
    model, meta = load_model()
    assert path.stat().st_size < 30e6
    assert len(meta["objects"]) == len(model.obj_ids) and meta["n_keypoints"] == model.n_keypoints
    r = meta["crop_size"]
    out = model(torch.rand(1, 3, r, r), [model.obj_ids[0]])
    assert out.shape == (1, model.n_keypoints, r, r)


def test_check_same_network_names_what_differs(tmp_path):
    model = _model()
    meta, _ = _meta(model)
    check_same_network(meta, tmp_path / "m.pt", model, 32)  # the same network: no error
    with pytest.raises(ValueError, match=r"m\.pt: was trained with crop_size=32, this run has 64"):
        check_same_network(meta, tmp_path / "m.pt", model, 64)
    with pytest.raises(ValueError, match="was trained with width=0.25, this run has 0.5"):
        check_same_network(meta, tmp_path / "m.pt", _model(width=0.5), 32)
    with pytest.raises(ValueError, match=r"serves objects \[1, 3\], this run \[1, 2\]"):
        check_same_network(meta, tmp_path / "m.pt", _model(ids=(1, 2)), 32)


def test_init_from_checkpoint_loads_matching_weights_only(tmp_path):
    model = _model()
    meta, kp = _meta(model, step=7)
    path = save_checkpoint(tmp_path / "m.pt", model, meta)
    fresh = _model(seed=5)
    assert init_from_checkpoint(fresh, path, crop_size=32, keypoints=kp)["step"] == 7
    for (k, a), b in zip(model.state_dict().items(), fresh.state_dict().values()):
        assert torch.equal(a, b), k
    with pytest.raises(ValueError, match="object 3's keypoints differ"):
        init_from_checkpoint(_model(), path, crop_size=32, keypoints={1: kp[1], 3: kp[3] + 0.001})
    with pytest.raises(ValueError, match="n_keypoints=4, this run has 5"):
        init_from_checkpoint(_model(n=5), path, crop_size=32, keypoints=kp)


def test_export_model_recomputes_the_floor_from_sigma(tmp_path):
    model = _model()
    continuous = 4 * math.log(2 * math.pi * math.e * 0.25**2)  # negative: no floor of a discrete target
    history = {"train": [{"step": 1, "loss": 30.0}, {"step": 2, "loss": 29.0}], "entropy_floor": continuous}
    meta, _ = _meta(model, sigma=0.25, history=history)
    repo = Path(ck.__file__).resolve().parents[1]
    meta["args"] = {"init_backbone": str(repo / "data" / "models" / "default.pt"), "out": "/elsewhere/run",
                    "lr": 1}
    src = save_checkpoint(tmp_path / "model.pt", model, meta)
    dst = export_model(src, tmp_path / "ship" / "small.pt", half=True)
    assert dst == tmp_path / "ship" / "small.pt"
    shipped, shipped_meta = load_model(dst)
    assert shipped_meta["dtype"] == "float16"
    # paths inside the repository are shipped relative to it; others as their name, without the folder
    assert shipped_meta["args"] == {"init_backbone": "data/models/default.pt", "out": "run", "lr": 1}
    for k, v in model.state_dict().items():
        assert torch.allclose(shipped.state_dict()[k].float(), v.float(), rtol=1e-3, atol=1e-3), k
    record = json.loads((tmp_path / "ship" / "small_history.json").read_text())
    floor = target_entropy(0.25, 4)
    assert record["entropy_floor"] == pytest.approx(floor) and floor > 0
    assert shipped_meta["history"] == record and record["train"] == history["train"]
    assert (tmp_path / "ship" / "small_loss_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in dst.parent.iterdir()) == ["small.pt", "small_history.json",
                                                            "small_loss_curve.png"]  # no temporary files


def test_a_training_budget_adds_the_budget_it_started_from():
    from kipode.checkpoint import training_budget

    first = training_budget(steps=100, batch_size=32, images=50, seconds=60.0, precision="bf16")
    assert first["run"] == first["total"] == {"steps": 100, "crops_seen": 3200, "images": 50, "seconds": 60.0,
                                              "precision": "bf16"}
    second = training_budget(steps=10, batch_size=8, images=None, seconds=5.0, precision="fp32",
                             init={"budget": first}, init_path="/tmp/run/stage1/model.pt")
    assert second["init"] == "model.pt"  # the file's name, never the machine's folder
    assert second["total"] == {"steps": 110, "crops_seen": 3280, "images": None, "seconds": 65.0,
                               "precision": "mixed"}
    unknown = training_budget(steps=10, batch_size=8, images=4, seconds=5.0, precision="fp32",
                              init={"step": 3}, init_path="default.pt")
    assert unknown["total"] is None and unknown["init_budget_known"] is False
    grown = training_budget(steps=10, batch_size=8, images=80, seconds=5.0, precision="bf16",
                            init={"budget": first}, init_path="stage1.pt", same_images=True)
    assert grown["total"]["images"] == 80  # the stages read one folder that grew: not 50 + 80


def test_export_puts_the_budget_on_the_reference_clock_when_the_clock_times_the_network(tmp_path):
    from kipode.checkpoint import training_budget
    from kipode.ledger import load_reference_clock

    step_s = load_reference_clock()["step_seconds"]["kipode"]
    budget = training_budget(steps=1000, batch_size=32, images=50, seconds=60.0, precision="fp32")
    shipped = KeypointUNet([1, 3], 4, width=0.5)  # the clock's setting: width 0.5, 64 px, batch 32
    meta = model_metadata(shipped, _meta(shipped)[1], crop_size=64, names={1: "box", 3: "can"},
                          budget=budget, args={"batch_size": 32})
    src = save_checkpoint(tmp_path / "a.pt", shipped, meta)
    _, out = load_model(export_model(src, tmp_path / "s.pt", clock_key="kipode"))
    assert out["budget"]["run"]["reference_seconds"] == pytest.approx(1000 * step_s)
    assert out["budget"]["total"]["reference_seconds"] == pytest.approx(1000 * step_s)
    assert out["budget"]["reference_clock"]["step_seconds"] == step_s
    # another width: the clock did not time it, the budget ships without a clock figure
    small = _model()
    meta = dict(_meta(small)[0], budget=budget)
    _, out = load_model(export_model(save_checkpoint(tmp_path / "b.pt", small, meta), tmp_path / "t.pt",
                                     clock_key="kipode"))
    assert out["budget"] == budget
    _, out = load_model(export_model(src, tmp_path / "u.pt"))  # no method named: no clock figure
    assert out["budget"] == budget
