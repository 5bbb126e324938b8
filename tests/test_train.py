"""Tests of kipode.train, kipode.data.training_set and ``python -m kipode train``: learning, exact
resuming, the training state, validation, records, the datasets, the CLI.

Most tests drive :func:`kipode.train.fit` with a small fake Dataset whose items have the format of
:class:`kipode.data.crops.CropDataset` (images of coloured blobs at the keypoints, Gaussian targets).
"""

from __future__ import annotations

import json
import math
import random

import numpy as np
import pytest
import torch
from torch.utils.data import Dataset

from kipode._rng import rng_state, set_rng_state
from kipode.checkpoint import (
    export_model,
    init_from_checkpoint,
    load_checkpoint,
    load_model,
    model_metadata,
    save_checkpoint,
)
from kipode.cli import main
from kipode.data.crops import target_entropy
from kipode.data.loading import collate
from kipode.distribution import rotation_distribution
from kipode.evaluate import EvalCase, evaluate_cases
from kipode.methods import method_for
from kipode.model import KeypointUNet, heatmap_loss, predict_log_heatmaps
from kipode.train import (
    TrainConfig,
    TrainState,
    _lr_factor,
    fit,
    quick_config,
    train_step,
    validate,
)

R_CROP = 32
N_KP = 4
F_CROP = 200.0  # focal length of the fake crops, pixels
WIDTH = 0.125  # a small U-Net keeps these tests fast


def _gaussians(uv: torch.Tensor, r: int, sigma: float = 1.0) -> torch.Tensor:
    g = torch.arange(r, dtype=torch.float32)
    d2 = (g[None, :, None] - uv[:, None, None, 1]) ** 2 + (g[None, None, :] - uv[:, None, None, 0]) ** 2
    return torch.softmax((-d2 / (2 * sigma**2)).flatten(1), -1).reshape(len(uv), r, r)  # (N, r, r)


class FakeCrops(Dataset):
    """Crop dicts like CropDataset's: keypoints of a random pose projected into an r x r crop.

    ``fail_after`` raises after that many item reads (a simulated crash mid-run).
    """

    def __init__(self, n: int, obj_ids=(1, 2), seed: int = 0, fail_after: int | None = None):
        g = torch.Generator().manual_seed(seed)
        self.keypoints = {i: 0.02 * (2 * torch.rand(N_KP, 3, generator=g) - 1) for i in obj_ids}
        self.K = torch.tensor([[F_CROP, 0, (R_CROP - 1) / 2], [0, F_CROP, (R_CROP - 1) / 2], [0, 0, 1]])
        q = torch.randn(n, 4, generator=g)
        q = q / q.norm(dim=1, keepdim=True)
        w, x, y, z = q.unbind(1)
        rows = [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]
        self.R = torch.stack(rows, 1).view(n, 3, 3)  # unit quaternions to rotation matrices
        self.obj = [obj_ids[i % len(obj_ids)] for i in range(n)]
        self.t = torch.tensor([0.0, 0.0, 0.5])
        self.reads, self.fail_after = 0, fail_after

    def __len__(self):
        return len(self.obj)

    def __getitem__(self, i):
        self.reads += 1
        if self.fail_after is not None and self.reads > self.fail_after:
            raise RuntimeError("simulated interruption")
        P = self.keypoints[self.obj[i]] @ self.R[i].T + self.t  # (N, 3)
        uv = (P @ self.K.T)[:, :2] / P[:, 2:3]
        target = _gaussians(uv, R_CROP)
        colours = torch.tensor([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [1.0, 1.0, 0]])
        peaks = (target / target.amax((-2, -1), keepdim=True)).flatten(1)  # (N, r*r), 1 at each keypoint
        image = (colours.T @ peaks).view(3, R_CROP, R_CROP)
        return {"image": image.clamp(0, 1), "target": target, "K": self.K, "R": self.R[i], "t": self.t,
                "t_est": self.t + 0.002, "obj_id": self.obj[i], "keypoints_2d": uv,
                "box": torch.tensor([0.0, 0.0, 32.0, 32.0])}


def _config(tmp_path, **kw):
    base = dict(out=str(tmp_path / "run"), epochs=3, batch_size=4, crop_size=R_CROP, width=WIDTH, lr=3e-3,
                seed=0, log_every=1, val_every=0, checkpoint_minutes=0.0, n_keypoints=N_KP, plot=False)
    base.update(kw)
    return TrainConfig(**base)


def _net(seed=0, ids=(1, 2)):
    torch.manual_seed(seed)
    return KeypointUNet(list(ids), N_KP, width=WIDTH)


def _quiet(_line):
    pass


def test_fit_learns(tmp_path):
    data = FakeCrops(24)
    hist = fit(_net(), data, _config(tmp_path, epochs=4, batch_size=8, lr=5e-3, checkpoint_minutes=5),
               keypoints=data.keypoints, log=_quiet)
    losses = [r["loss"] for r in hist["train"]]
    assert len(losses) == 12
    # The loss starts near N log(r^2) (a flat heatmap) and must fall well below it.
    assert losses[0] == pytest.approx(N_KP * math.log(R_CROP**2), rel=0.1)
    assert np.mean(losses[-3:]) < 0.93 * losses[0]
    assert all(r["images_per_s"] > 0 for r in hist["train"])


def test_bf16_autocast_trains_like_float32(tmp_path):
    """precision="bf16": bfloat16 convolutions, float32 weights and log-softmax; the loss still falls."""
    data = FakeCrops(24)
    runs = {}
    for precision in ("fp32", "bf16"):
        hist = fit(_net(), data, _config(tmp_path / precision, epochs=4, batch_size=8, lr=5e-3,
                                         precision=precision), keypoints=data.keypoints, log=_quiet)
        runs[precision] = [r["loss"] for r in hist["train"]]
    # the same first batch: bfloat16 (8 bits of mantissa) moves the loss by well under 1 %
    assert runs["bf16"][0] == pytest.approx(runs["fp32"][0], rel=0.01)
    assert np.mean(runs["bf16"][-3:]) < 0.93 * runs["bf16"][0]
    model, _ = load_model(tmp_path / "bf16" / "run" / "model.pt")
    assert all(v.dtype == torch.float32 for v in model.state_dict().values() if v.is_floating_point())


def test_progress_off_prints_no_bar(tmp_path, capsys):
    data = FakeCrops(8)
    lines = []
    fit(_net(), data, _config(tmp_path, epochs=1, progress=False), keypoints=data.keypoints, log=lines.append)
    captured = capsys.readouterr()
    assert "step/s" not in captured.err and "it/s" not in captured.err
    assert any(line.startswith("step 2/2") for line in lines)  # the log lines still come


def test_resume_after_a_crash_is_exact(tmp_path):
    data = FakeCrops(12)
    full = fit(_net(), data, _config(tmp_path / "a", epochs=2), keypoints=data.keypoints, log=_quiet)
    straight = _net()
    straight.load_state_dict(load_checkpoint(tmp_path / "a" / "run" / "last.pt")["state_dict"])

    crashing = FakeCrops(12, fail_after=4 * 4 + 2)  # dies while reading the 5th batch, in epoch 2
    with pytest.raises(RuntimeError, match="simulated interruption"):
        fit(_net(), crashing, _config(tmp_path / "b", epochs=2), keypoints=data.keypoints, log=_quiet)
    ckpt = load_checkpoint(tmp_path / "b" / "run" / "last.pt")
    assert ckpt["training"]["step"] == 4
    lines = []
    resumed_hist = fit(_net(seed=9), FakeCrops(12), _config(tmp_path / "b", epochs=2, resume=True),
                       keypoints=data.keypoints, log=lines.append)
    assert any("resumed from" in line and "at step 4" in line for line in lines)
    resumed = _net()
    resumed.load_state_dict(load_checkpoint(tmp_path / "b" / "run" / "last.pt")["state_dict"])
    for (k, a), b in zip(straight.state_dict().items(), resumed.state_dict().values()):
        assert torch.equal(a, b), k
    assert [r["loss"] for r in resumed_hist["train"]] == [r["loss"] for r in full["train"]]


def test_records_and_exported_model(tmp_path):
    data = FakeCrops(8)
    cfg = _config(tmp_path, epochs=2, plot=True)
    fit(_net(), data, cfg, keypoints=data.keypoints, names={1: "one", 2: "two"}, log=_quiet)
    out = tmp_path / "run"
    model, meta = load_model(out / "model.pt")
    assert meta["step"] == 4 and meta["final"] is True and meta["crop_size"] == R_CROP
    assert [o["name"] for o in meta["objects"]] == ["one", "two"]
    assert meta["args"]["lr"] == cfg.lr
    budget = meta["budget"]  # the ledger's fields: a run from scratch is its own total
    assert budget["run"]["steps"] == 4 and budget["run"]["crops_seen"] == 4 * cfg.batch_size
    assert budget["init"] is None and budget["total"] == budget["run"] and budget["run"]["seconds"] > 0
    assert load_checkpoint(out / "model.pt")["training"] is None  # the lean file holds no optimizer
    hist = json.loads((out / "history.json").read_text())
    assert [r["step"] for r in hist["train"]] == [1, 2, 3, 4]
    png = (out / "loss_curve.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000
    # Resuming a finished run does nothing and says so.
    lines = []
    fit(_net(), data, _config(tmp_path, epochs=2, resume=True), keypoints=data.keypoints, log=lines.append)
    assert any("nothing to do" in line for line in lines)


def test_export_model_ships_the_weights_records_and_exact_floor(tmp_path):
    data = FakeCrops(8)  # the targets' width does not matter here, only the recorded sigma
    fit(_net(), data, _config(tmp_path, epochs=1, sigma=0.25), keypoints=data.keypoints, log=_quiet)
    src = tmp_path / "run" / "model.pt"
    ckpt = load_checkpoint(src)
    assert ckpt["meta"]["history"]["entropy_floor"] == pytest.approx(target_entropy(0.25, N_KP))
    # A record written by an older fit, with the continuous formula (negative here), gets the exact floor.
    model, meta = load_model(src)
    meta["history"]["entropy_floor"] = N_KP * math.log(2 * math.pi * math.e * 0.25**2)
    save_checkpoint(src, model, meta)
    dst = export_model(src, tmp_path / "ship" / "small.pt", half=True)
    shipped, shipped_meta = load_model(dst)
    for k, v in model.state_dict().items():
        assert torch.allclose(shipped.state_dict()[k].float(), v.float(), rtol=1e-3, atol=1e-3), k
    record = json.loads((tmp_path / "ship" / "small_history.json").read_text())
    floor = target_entropy(0.25, N_KP)
    assert record["entropy_floor"] == pytest.approx(floor) and floor > 0
    assert shipped_meta["history"]["entropy_floor"] == record["entropy_floor"]
    assert record["train"] == meta["history"]["train"]
    assert (tmp_path / "ship" / "small_loss_curve.png").read_bytes()[:4] == b"\x89PNG"


def test_resume_refuses_another_architecture(tmp_path):
    data = FakeCrops(8)
    fit(_net(), data, _config(tmp_path, epochs=1), keypoints=data.keypoints, log=_quiet)
    torch.manual_seed(0)
    wider = KeypointUNet([1, 2], N_KP, width=0.5)
    with pytest.raises(ValueError, match="width=0.125, this run has 0.5"):
        fit(wider, data, _config(tmp_path, epochs=1, resume=True, width=0.5), keypoints=data.keypoints,
            log=_quiet)


def test_init_from_checkpoint_starts_from_the_trained_weights(tmp_path):
    data = FakeCrops(24)
    hist = fit(_net(), data, _config(tmp_path, epochs=4, batch_size=8, lr=5e-3), keypoints=data.keypoints,
               log=_quiet)
    path = tmp_path / "run" / "model.pt"
    fresh = _net(seed=5)
    meta = init_from_checkpoint(fresh, path, crop_size=R_CROP, keypoints=data.keypoints)
    assert meta["step"] == 12
    trained, _ = load_model(path)
    for (k, a), b in zip(trained.state_dict().items(), fresh.state_dict().values()):
        assert torch.equal(a, b), k
    # Fine-tuning starts where the first run ended, far below a fresh network's first loss.
    tuned = fit(fresh, data, _config(tmp_path / "tune", epochs=1, batch_size=8, lr=1e-3),
                keypoints=data.keypoints, log=_quiet)
    assert tuned["train"][0]["loss"] < 0.97 * hist["train"][0]["loss"]
    assert tuned["train"][0]["loss"] == pytest.approx(hist["train"][-1]["loss"], rel=0.05)
    with pytest.raises(ValueError, match="width=0.125, this run has 0.5"):
        init_from_checkpoint(KeypointUNet([1, 2], N_KP, width=0.5), path, crop_size=R_CROP,
                             keypoints=data.keypoints)
    with pytest.raises(ValueError, match="crop_size=32, this run has 64"):
        init_from_checkpoint(_net(), path, crop_size=64, keypoints=data.keypoints)
    moved = {i: kp + 0.001 for i, kp in data.keypoints.items()}
    with pytest.raises(ValueError, match="object 1's keypoints differ"):
        init_from_checkpoint(_net(), path, crop_size=R_CROP, keypoints=moved)


def test_config_errors(tmp_path):
    with pytest.raises(ValueError, match="crop_size: must be a multiple of 32"):
        _config(tmp_path, crop_size=48).check()
    with pytest.raises(ValueError, match="device"):
        _config(tmp_path, device="tpu").check()
    with pytest.raises(ValueError, match="precision: must be one of"):
        _config(tmp_path, precision="fp8").check()
    assert TrainConfig(sigma=0).check().sigma == 0  # sigma 0: one-hot targets
    for sigma in (-0.5, float("nan")):
        with pytest.raises(ValueError, match="sigma: must be a number of pixels >= 0"):
            TrainConfig(sigma=sigma).check()
    data = FakeCrops(3)
    with pytest.raises(ValueError, match="batch_size: 4 is larger than the training set"):
        fit(_net(), data, _config(tmp_path), keypoints=data.keypoints, log=_quiet)


def test_lr_schedule():
    total, warm = 1000, 50
    f = [_lr_factor(s, total, warm) for s in range(total + 1)]
    assert f[warm - 1] == 1.0 and all(a < b for a, b in zip(f[: warm - 1], f[1:warm]))
    assert all(a >= b for a, b in zip(f[warm:], f[warm + 1:]))
    assert f[-1] == pytest.approx(0.02)


def test_rng_state_round_trip():
    state = rng_state()
    a = (torch.rand(3), np.random.rand(3), random.random())  # noqa: NPY002 - the global RNG is the point
    set_rng_state(state)
    b = (torch.rand(3), np.random.rand(3), random.random())  # noqa: NPY002
    assert torch.equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and a[2] == b[2]


def test_validate_flat_heatmaps_give_the_uniform_score():
    data = FakeCrops(4)
    net = _net()
    with torch.no_grad():
        net.head.weight.zero_()
        net.head.bias.zero_()  # every heatmap flat: the rotation distribution is uniform
    res = validate(method_for(net, keypoints=data.keypoints), [data[i] for i in range(4)], recursion=0,
                   names={1: "a", 2: "b"})
    assert set(res["objects"]) == {"a", "b"} and res["n"] == 4
    assert res["mean_ll"] == pytest.approx(-math.log(math.pi**2), abs=1e-4)


def test_validate_equals_the_evaluation_protocol():
    data = FakeCrops(6)
    items = [data[i] for i in range(6)]
    for it in items[::2]:
        del it["t"]  # validation items may lack the true position: only R and t_est count
    net, names = _net(seed=3), {1: "a", 2: "b"}
    res = validate(method_for(net, keypoints=data.keypoints), items, recursion=1, names=names)
    assert res["n"] == 6 and res["seconds"] > 0 and res["infer_images_per_s"] > 0
    log_h = predict_log_heatmaps(net, torch.stack([it["image"] for it in items]),
                                 torch.tensor([it["obj_id"] for it in items]))
    cases = [EvalCase(names[it["obj_id"]], lh, data.keypoints[it["obj_id"]], it["K"], it["t_est"], it["R"],
                      it.get("t", it["t_est"])) for it, lh in zip(items, log_h)]
    ref = evaluate_cases(cases, recursion=1, progress=False)
    assert res["objects"] == ref.per_object_mean_ll() and res["mean_ll"] == ref.mean_ll
    # and a second way: each crop's distribution read at the true rotation, meaned per object
    lls = {"a": [], "b": []}
    for it, lh in zip(items, log_h):
        dist = rotation_distribution(lh, data.keypoints[it["obj_id"]], it["K"], it["t_est"], recursion=1)
        lls[names[it["obj_id"]]].append(float(dist.log_likelihood(it["R"])))
    assert res["objects"] == pytest.approx({k: np.mean(v) for k, v in lls.items()}, abs=1e-9)


def test_train_state_save_and_restore_continue_exactly(tmp_path):
    data = FakeCrops(16)
    batches = [collate([data[i] for i in range(j, j + 4)]) for j in range(0, 16, 4)]

    def fresh(seed):
        net = _net(seed=seed).train()
        return TrainState.start(net, lr=3e-3, weight_decay=1e-4, total_steps=8, steps_per_epoch=4)

    state = fresh(0)
    for b in batches[:2]:
        train_step(state, b)
    assert (state.step, state.step_in_epoch) == (2, 2)
    meta = model_metadata(state.model, data.keypoints, crop_size=R_CROP, history=state.history)
    state.save(tmp_path / "last.pt", meta)
    opt_at_save = {i: {k: v.clone() for k, v in st.items()}
                   for i, st in state.optimizer.state_dict()["state"].items()}
    draws = (torch.rand(3), np.random.rand(2), random.random())  # noqa: NPY002 - the global RNG is saved
    straight = [train_step(state, b) for b in batches[2:]]

    restored = fresh(9)
    torch.manual_seed(123)
    restored.restore(tmp_path / "last.pt", crop_size=R_CROP, log=_quiet)
    assert (restored.step, restored.epoch, restored.step_in_epoch) == (2, 0, 2)
    for i, st in restored.optimizer.state_dict()["state"].items():
        assert all(torch.equal(v, opt_at_save[i][k]) for k, v in st.items()), i
    again = (torch.rand(3), np.random.rand(2), random.random())  # noqa: NPY002
    assert torch.equal(draws[0], again[0]) and np.array_equal(draws[1], again[1]) and draws[2] == again[2]
    assert [train_step(restored, b) for b in batches[2:]] == straight
    assert restored.scheduler.get_last_lr() == state.scheduler.get_last_lr()
    for (k, a), b in zip(state.model.state_dict().items(), restored.model.state_dict().values()):
        assert torch.equal(a, b), k
    save_checkpoint(tmp_path / "model.pt", state.model, meta)
    with pytest.raises(ValueError, match="holds no training state"):
        fresh(0).restore(tmp_path / "model.pt", crop_size=R_CROP)
    with pytest.raises(ValueError, match="crop_size=32, this run has 64"):
        fresh(0).restore(tmp_path / "last.pt", crop_size=64)


def test_make_datasets_uses_the_objects_keypoints(tmp_path):
    import kipode.train
    from kipode.data import training_set
    from kipode.keypoints import object_keypoints
    from kipode.objects import make_object

    assert kipode.train.make_datasets is training_set.make_datasets
    assert (kipode.train.TRAIN_SEED_OFFSET, kipode.train.VAL_SEED_OFFSET) == (10_000, 20_000)
    lines = []
    config = quick_config(out=str(tmp_path), progress=False)
    train_set, val_items, keypoints, names = training_set.make_datasets(config, log=lines.append)
    objs = [make_object(n) for n in config.objects]
    expected = object_keypoints(objs, n=config.n_keypoints, seed=0)
    assert names == {o.obj_id: o.name for o in objs} and sorted(keypoints) == sorted(expected)
    for i, kp in keypoints.items():
        assert kp.dtype == torch.float32 and torch.equal(kp, expected[i]), i
    assert len(train_set) > 0 and train_set[0]["image"].shape == (3, config.crop_size, config.crop_size)
    assert 1 <= len(val_items) <= len(objs) and all(it["obj_id"] in keypoints for it in val_items)
    assert any(line.startswith("synthetic data ready in") for line in lines)


def test_cli_quick_run(tmp_path, capsys):
    out = tmp_path / "quick"
    assert main(["train", "--quick", "--out", str(out), "--seed", "3"]) == 0
    model, meta = load_model(out / "model.pt")
    assert meta["args"]["quick"] is True and meta["step"] == meta["args"]["max_steps"]
    assert [o["name"] for o in meta["objects"]] == ["box", "clamp"]
    assert f"model: {out}/model.pt" in capsys.readouterr().out


def test_cli_init_fine_tunes_a_model(tmp_path, capsys):
    first = tmp_path / "first"
    assert main(["train", "--quick", "--out", str(first)]) == 0
    second = tmp_path / "second"
    assert main(["train", "--quick", "--out", str(second), "--init", str(first / "model.pt")]) == 0
    assert f"init: weights from {first / 'model.pt'}" in capsys.readouterr().err
    _, meta = load_model(second / "model.pt")
    assert meta["args"]["init"] == str(first / "model.pt")
    # Resuming the fine-tuned run takes its own last.pt, not the init weights again.
    again = ["train", "--quick", "--out", str(second), "--init", str(first / "model.pt"), "--resume"]
    assert main(again) == 0
    assert f"is not used, the run resumes from {second / 'last.pt'}" in capsys.readouterr().err


def test_cli_errors(tmp_path, capsys):
    assert main(["train", "--crop-size", "40", "--out", str(tmp_path)]) == 2
    assert "crop_size: must be a multiple of 32" in capsys.readouterr().err
    assert main([]) == 2
    with pytest.raises(SystemExit):
        main(["train", "--epochs", "many"])


def test_the_train_command_has_one_option_per_config_field_with_its_default():
    """Configs make the command line: every TrainConfig field is an option (help from its doc) whose
    parsed default is the field's, and a value given reaches the config."""
    import argparse
    import dataclasses

    from kipode._configs import from_args
    from kipode.cli.train import _given, add_parser

    sub = argparse.ArgumentParser().add_subparsers()
    add_parser(sub)
    parser = sub.choices["train"]
    dests = {a.dest: a for a in parser._actions}
    for f in dataclasses.fields(TrainConfig):
        assert f.name in dests and dests[f.name].help, f.name
    args = parser.parse_args(["--no-augment", "--cutout", "0.5", "--objects", "box", "clamp"])
    assert _given(args) == {"augment", "cutout", "objects"}
    config = from_args(TrainConfig, args)
    assert (config.augment, config.cutout, config.objects) == (False, 0.5, ["box", "clamp"])
    assert dataclasses.replace(config, augment=True, cutout=0.0, objects=None) == TrainConfig()


def test_cli_quick_mode_never_overrides_an_option_given(tmp_path, capsys):
    """The README's ``train --epochs 2 --quick`` trains 2 epochs (quick mode's 4-step cap lifted);
    ``--batch-size`` given wins too; the options not given take quick mode's values."""
    out = tmp_path / "q"
    assert main(["train", "--quick", "--epochs", "2", "--batch-size", "2", "--out", str(out)]) == 0
    assert "quick mode (--quick): the options given win" in capsys.readouterr().err
    _, meta = load_model(out / "model.pt")
    args = meta["args"]
    assert (args["epochs"], args["batch_size"], args["max_steps"]) == (2, 2, None)
    assert (args["crop_size"], args["width"], args["images_per_object"]) == (32, 0.25, 3)  # quick's
    assert meta["epoch"] == 2.0 and meta["step"] % 2 == 0 and meta["step"] >= 4
    # an option given with its default value is given too: quick mode does not replace it
    quick = tmp_path / "q2"
    assert main(["train", "--quick", "--max-steps", "1", "--crop-size", "64", "--out", str(quick)]) == 0
    _, meta = load_model(quick / "model.pt")
    assert meta["crop_size"] == 64 and meta["step"] == 1


def test_train_step_follows_the_reference_step_for_20_steps():
    """The fast step (the head's scores into Eq. 7, fused AdamW) against the plain one (log-heatmaps
    into Eq. 7, AdamW's for-each kernel).

    Both compute the same loss and gradient to float32 rounding (the first step, tightly). Over
    later steps the two drift apart by more than rounding: Adam divides each gradient by its own
    running scale, so parameters whose gradients are near zero take lr-sized steps in whatever
    direction rounding gives them. The plain step run on 1 thread instead of 2 drifts as much
    (0.22 nats against this change's 0.12 on this 20-step run, measured when this test was written),
    so over 20 steps the test asks for the same losses to 1 % only.
    """
    data = collate([FakeCrops(8)[i] for i in range(8)])
    fast_net, ref_net = _net(), _net()
    state = TrainState.start(fast_net, lr=3e-3, weight_decay=1e-4, total_steps=20, steps_per_epoch=20)
    assert state.optimizer.defaults["fused"] is True
    ref = TrainState.start(ref_net, lr=3e-3, weight_decay=1e-4, total_steps=20, steps_per_epoch=20)
    ref.optimizer = torch.optim.AdamW(ref_net.parameters(), lr=3e-3, weight_decay=1e-4, foreach=True)
    ref.scheduler = torch.optim.lr_scheduler.LambdaLR(ref.optimizer, lambda s: _lr_factor(s, 20, 1))
    fast_net.train()
    ref_net.train()
    fast_losses, ref_losses = [], []
    for step in range(20):
        fast_losses.append(train_step(state, data))
        loss = heatmap_loss(ref_net(data["image"], data["obj_id"]), data["target"])
        ref.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if step == 0:  # the same gradient before any step (fused AdamW leaves .grad as it found it)
            assert all(torch.allclose(a.grad, b.grad, rtol=1e-3, atol=1e-7)
                       for a, b in zip(fast_net.parameters(), ref_net.parameters()))
        ref.optimizer.step()
        ref.scheduler.step()
        ref_losses.append(float(loss.detach()))
    assert abs(fast_losses[0] - ref_losses[0]) < 1e-5 * ref_losses[0]
    assert fast_losses[-1] < fast_losses[0] - 0.5  # it learns
    assert max(abs(a - b) / b for a, b in zip(fast_losses, ref_losses)) < 1e-2
