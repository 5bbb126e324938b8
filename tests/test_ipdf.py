"""Tests of kipode.baselines.ipdf (the IPDF baseline), kipode.camera.crop_view_rotation, and IPDF
through training, checkpoints and ``python -m kipode evaluate``."""

from __future__ import annotations

import json
import math

import pytest
import torch

from kipode.baselines.ipdf import (
    IPDF,
    evaluate_ipdf,
    positional_encoding,
    predict_distributions,
    query_loss,
    training_queries,
)
from kipode.camera import crop_view_rotation, project
from kipode.checkpoint import check_same_network, load_model, model_metadata, save_checkpoint
from kipode.distribution import LOG_UNIFORM
from kipode.methods import method_for
from kipode.model import KeypointUNet
from kipode.so3 import geodesic_distance, healpix_grid, random_rotations
from kipode.train import TrainConfig, fit, validate
from tests.test_train import R_CROP, FakeCrops

GEN = lambda s: torch.Generator().manual_seed(s)  # noqa: E731


def _net(seed: int = 0, ids=(1, 2)) -> IPDF:
    torch.manual_seed(seed)
    return IPDF(list(ids), width=0.125, hidden=32, layers=2, frequencies=2)


def _rz(a: float) -> torch.Tensor:
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


# ----------------------------------------------------------------------------- the crop's view


def test_crop_view_rotation_is_the_identity_for_a_centred_crop_and_a_rotation_else():
    K = torch.tensor([[250.0, 0, 31.5], [0, 250.0, 31.5], [0, 0, 1]], dtype=torch.float64)
    assert torch.allclose(crop_view_rotation(K, 64), torch.eye(3, dtype=torch.float64), atol=1e-12)
    off = torch.tensor([[250.0, 0, -40.0], [0, 250.0, 90.0], [0, 0, 1]], dtype=torch.float64)  # off-centre
    W = crop_view_rotation(torch.stack([K, off]), 64)  # (2, 3, 3)
    assert W.shape == (2, 3, 3)
    assert torch.allclose(W @ W.transpose(-1, -2), torch.eye(3, dtype=W.dtype).expand(2, 3, 3), atol=1e-12)
    assert torch.allclose(torch.linalg.det(W), torch.ones(2, dtype=W.dtype), atol=1e-12)
    # The view's optical axis is the ray through the crop's centre pixel.
    z_cam = W[1, 2]  # the view's z axis in camera coordinates
    assert torch.allclose(project(z_cam, off), torch.tensor([31.5, 31.5], dtype=W.dtype), atol=1e-9)


def test_crop_view_rotation_undoes_an_in_plane_rotation_of_the_crop():
    K = torch.tensor([[250.0, 0, 31.5], [0, 250.0, 31.5], [0, 0, 1]], dtype=torch.float64)
    c = 31.5
    for a in (0.2, -0.25):
        # The crop turned by a about its centre (the training augmentation): pixels rotate by a.
        T = torch.tensor([[1, 0, c], [0, 1, c], [0, 0, 1]], dtype=torch.float64)
        A = T @ _rz(a) @ torch.linalg.inv(T)
        W = crop_view_rotation(A @ K, 64)
        # An axis that points along the image's +u now points at angle a in the crop: the view
        # sees cam_R_obj turned by a about the optical axis.
        assert torch.allclose(W, _rz(a), atol=1e-12)


def test_crop_view_rotation_errors():
    with pytest.raises(ValueError, match="size"):
        crop_view_rotation(torch.eye(3), 0)
    with pytest.raises(ValueError, match="K"):
        crop_view_rotation(torch.eye(2), 8)


# ----------------------------------------------------------------------------- the network and its loss


def test_positional_encoding_holds_the_matrix_and_its_harmonics():
    R = random_rotations(5, generator=GEN(0), dtype=torch.float64)
    pe = positional_encoding(R, 3)
    assert pe.shape == (5, 63)
    assert torch.equal(pe[:, :9], R.flatten(-2))
    assert torch.allclose(pe[:, 9:18], torch.sin(math.pi * R.flatten(-2)))
    assert torch.allclose(pe[:, 54:63], torch.cos(4 * math.pi * R.flatten(-2)))
    assert positional_encoding(R, 0).shape == (5, 9)


def test_forward_shapes_and_shared_queries_equal_per_image_ones():
    net = _net().eval()
    images = torch.rand(3, 3, 32, 32, generator=GEN(1))
    ids = torch.tensor([1, 2, 1])
    Q = random_rotations(7, generator=GEN(2))
    shared = net(images, ids, Q)  # (3, 7)
    per_image = net(images, ids, Q.expand(3, 7, 3, 3))
    assert shared.shape == (3, 7) and torch.allclose(shared, per_image, atol=1e-6)
    # The object matters: the same image as another object scores differently.
    assert not torch.allclose(net(images, torch.tensor([2, 2, 2]), Q), shared)
    with pytest.raises(ValueError, match="unknown object ids"):
        net(images, torch.tensor([1, 9, 1]), Q)
    with pytest.raises(ValueError, match="queries"):
        net(images, ids, Q.expand(2, 7, 3, 3))


def test_query_loss_reads_as_a_negative_log_density():
    # Uniform scores: the truth's density is the uniform -log(pi^2), whatever the number of queries.
    for q in (73, 577):
        assert query_loss(torch.zeros(4, q)).item() == pytest.approx(-LOG_UNIFORM, abs=1e-5)
    # All mass on the truth: the density of one cell of volume pi^2 / Q.
    s = torch.full((2, 73), -1e4)
    s[:, 0] = 0.0
    assert query_loss(s).item() == pytest.approx(-(math.log(73) + LOG_UNIFORM), abs=1e-5)


def test_training_queries_are_the_truth_then_a_turned_grid():
    R = random_rotations(2, generator=GEN(3))
    q = training_queries(R, 1, generator=GEN(4))
    assert q.shape == (2, 1 + 576, 3, 3) and torch.equal(q[:, 0], R)
    grid = healpix_grid(1)
    turn = q[0, 1:] @ grid.transpose(-1, -2)  # the same rotation for every cell
    assert torch.allclose(turn, turn[:1].expand_as(turn), atol=1e-5)
    assert geodesic_distance(turn[0], torch.eye(3)) > 1e-3  # turned, not the grid itself
    assert torch.equal(q[0, 1:], q[1, 1:])  # the batch shares one grid


# ----------------------------------------------------------------------------- distributions and evaluation


def test_predicted_distributions_are_normalised_and_read_the_view():
    net = _net()
    images = torch.rand(2, 3, 32, 32, generator=GEN(5))
    K = torch.tensor([[200.0, 0, 15.5], [0, 200.0, 15.5], [0, 0, 1]], dtype=torch.float64)
    K2 = torch.tensor([[200.0, 0, -30.0], [0, 200.0, 60.0], [0, 0, 1]], dtype=torch.float64)
    dists = predict_distributions(net, images, torch.tensor([1, 2]), torch.stack([K, K2]), recursion=1,
                                  chunk=100)
    assert len(dists) == 2
    for d in dists:
        assert d.recursion == 1 and float(d.mass.sum()) == pytest.approx(1.0, abs=1e-12)
        # density w.r.t. the measure of volume pi^2: the masses are density * pi^2 / M
        assert torch.allclose(d.mass, (d.log_density - LOG_UNIFORM - math.log(576)).exp(), atol=1e-12)
    # Cell j of the second crop is the network's score of its view W @ G_j, normalised.
    W = crop_view_rotation(K2, 32)
    G = healpix_grid(1, dtype=torch.float64)
    with torch.no_grad():
        scores = net(images[1:], torch.tensor([2]), (W @ G).float())[0].double()
    ld = torch.log_softmax(scores, 0) + math.log(576) + LOG_UNIFORM
    assert torch.allclose(dists[1].log_density, ld, atol=1e-5)
    with pytest.raises(ValueError, match="recursion"):
        predict_distributions(net, images, torch.tensor([1, 2]), torch.stack([K, K2]), recursion=5)


def test_an_untrained_network_scores_near_uniform_and_validate_agrees_with_evaluate():
    torch.manual_seed(0)
    net = IPDF([1, 2], width=0.125, hidden=32, layers=2)
    torch.nn.init.zeros_(net.mlp[-1].weight)  # constant scores: exactly the uniform distribution
    data = FakeCrops(6)
    items = [data[i] for i in range(6)]
    res = evaluate_ipdf(net, items, recursion=1, names={1: "a", 2: "b"}, progress=False)
    assert res.method == "ipdf" and res.approx is None and list(res.objects) == ["a", "b"]
    assert res.mean_ll == pytest.approx(LOG_UNIFORM, abs=1e-9)
    assert res.to_json()["method"] == "ipdf" and "method ipdf" in res.table()
    v = validate(method_for(net), items, recursion=1, names={1: "a", 2: "b"})
    assert v["mean_ll"] == pytest.approx(res.mean_ll, abs=1e-12) and v["n"] == 6


# ----------------------------------------------------------------------------- training and checkpoints


def _config(tmp_path, **kw):
    base = dict(method="ipdf", out=str(tmp_path / "run"), epochs=8, batch_size=4, crop_size=R_CROP,
                width=0.125, lr=3e-3, seed=0, log_every=1, val_every=0, checkpoint_minutes=0.0, plot=False,
                progress=False,
                ipdf_hidden=32, ipdf_layers=2, ipdf_frequencies=2, ipdf_queries_recursion=0)
    base.update(kw)
    return TrainConfig(**base)


def test_training_lowers_the_loss_and_the_checkpoint_round_trips(tmp_path):
    data = FakeCrops(8)
    net = _net()
    history = fit(net, data, _config(tmp_path), keypoints={}, val_items=[data[i] for i in range(4)],
                  log=lambda _: None)
    losses = [r["loss"] for r in history["train"]]
    assert len(losses) == 16
    assert sum(losses[-4:]) / 4 < sum(losses[:4]) / 4 - 0.2, losses  # it learns the 8 crops' rotations
    assert history["entropy_floor"] is None and len(history["val"]) == 8
    model, meta = load_model(tmp_path / "run" / "model.pt")
    assert isinstance(model, IPDF) and meta["method"] == "ipdf"
    assert meta["ipdf"] == {"width": 0.125, "hidden": 32, "layers": 2, "frequencies": 2}
    for k, v in net.state_dict().items():
        assert torch.equal(v.cpu(), model.state_dict()[k]), k
    images = torch.stack([data[i]["image"] for i in range(2)])
    Q = random_rotations(5, generator=GEN(6))
    net.eval()
    assert torch.allclose(net(images, torch.tensor([1, 2]), Q), model(images, torch.tensor([1, 2]), Q))


def test_checkpoints_know_their_method(tmp_path):
    from kipode.methods import check_run_config

    net = _net()
    path = save_checkpoint(tmp_path / "i.pt", net, model_metadata(net, None, crop_size=32))
    meta = load_model(path)[1]
    check_same_network(meta, path, _net(seed=1), 32)  # same architecture: fine
    with pytest.raises(ValueError, match="is a ipdf network, this run trains kipode"):
        check_same_network(meta, path, KeypointUNet([1, 2], 4, width=0.125), 32)
    with pytest.raises(ValueError, match="ipdf"):
        check_same_network(meta, path, IPDF([1, 2], width=0.125, hidden=16, layers=2, frequencies=2), 32)
    with pytest.raises(ValueError, match="init_backbone"):
        check_run_config(TrainConfig(method="ipdf", init_backbone="x.pt"))
    with pytest.raises(ValueError, match="method"):
        TrainConfig(method="spyropose").check()


def test_cli_evaluates_an_ipdf_checkpoint_on_the_same_protocol(tmp_path, monkeypatch, capsys):
    from kipode.cli import main
    from kipode.objects import OBJECT_NAMES

    monkeypatch.setenv("KIPODE_CACHE", str(tmp_path / "cache"))
    torch.manual_seed(0)
    net = IPDF(list(range(1, len(OBJECT_NAMES) + 1)), width=0.125, hidden=16, layers=2)
    names = dict(enumerate(OBJECT_NAMES, start=1))
    path = save_checkpoint(tmp_path / "ipdf.pt", net, model_metadata(net, None, crop_size=32, names=names))
    out = tmp_path / "e.json"
    assert main(["evaluate", "--checkpoint", str(path), "--seed", "3", "--images-per-object", "1",
                 "--recursion", "1", "--json", str(out), "--no-progress"]) == 0
    js = json.loads(out.read_text())
    assert js["method"] == "ipdf" and js["recursion"] == 1 and set(js["objects"]) == set(OBJECT_NAMES)
    assert all(o["n"] == 1 for o in js["objects"].values()) and "distributions" in js["seconds"]
    assert js["processes"] == 1
    assert main(["evaluate", "--checkpoint", str(path), "--seed", "3", "--images-per-object", "1",
                 "--recursion", "1", "--approx", "independent", "--no-progress"]) != 0
    assert "approximations of the keypoint likelihood apply to Ki-Pode" in capsys.readouterr().err


def test_ipdf_checks_its_own_options_and_ki_pode_ignores_them():
    """IPDF's settings live with IPDF: a bad ``ipdf_*`` option is an error for an IPDF run only."""
    from kipode.config import TrainConfig
    from kipode.methods import check_run_config

    bad = dict(ipdf_hidden=0)
    assert check_run_config(TrainConfig(**bad)).ipdf_hidden == 0  # Ki-Pode never reads it
    with pytest.raises(ValueError, match="ipdf_hidden: must be a positive int"):
        check_run_config(TrainConfig(method="ipdf", **bad))
    with pytest.raises(ValueError, match="ipdf_queries_recursion: must be in 0..3"):
        check_run_config(TrainConfig(method="ipdf", ipdf_queries_recursion=4))
    with pytest.raises(ValueError, match="init_backbone, pretrained: only for method 'kipode'"):
        check_run_config(TrainConfig(method="ipdf", init_backbone="x.pt"))
    with pytest.raises(ValueError, match="method: must be one of"):
        check_run_config(TrainConfig(method="spyro"))
