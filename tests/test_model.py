"""Tests of kipode.model: the ResNet-18 U-Net, its heads, ImageNet loading, the Eq. 7 loss, predict."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from kipode._checks import ShapeError
from kipode.model import (
    KeypointUNet,
    ResNet18Encoder,
    count_parameters,
    heatmap_cross_entropy,
    heatmap_loss,
    heatmap_loss_from_logits,
    load_imagenet_weights,
    predict_log_heatmaps,
)
from tests.helpers import BATCH_SHAPES, FLOAT_DTYPES


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(0)
    return KeypointUNet([1, 4, 7], n_keypoints=5, width=0.25).eval()


def test_encoder_is_resnet18():
    # torchvision's resnet18 has 11,689,512 parameters, of which its fc layer holds 512 * 1000 + 1000.
    assert count_parameters(ResNet18Encoder(width=1.0)) == 11_689_512 - 513_000
    feats = ResNet18Encoder(width=0.5)(torch.zeros(2, 3, 64, 64))
    assert [tuple(f.shape) for f in feats] == [(2, 32, 32, 32), (2, 32, 16, 16), (2, 64, 8, 8),
                                               (2, 128, 4, 4), (2, 256, 2, 2)]


def test_width_scales_parameters_quadratically():
    n1 = count_parameters(KeypointUNet([1], 16, width=1.0))
    n_half = count_parameters(KeypointUNet([1], 16, width=0.5))
    assert 0.23 < n_half / n1 < 0.27


@pytest.mark.parametrize("size,batch", [(32, 3), (64, 1)])
def test_output_is_log_softmax_over_pixels(net, size, batch):
    out = net(torch.rand(batch, 3, size, size), torch.tensor([1, 7, 4][:batch]))
    assert out.shape == (batch, 5, size, size) and out.dtype == torch.float32
    lse = torch.logsumexp(out.flatten(-2), dim=-1)
    torch.testing.assert_close(lse, torch.zeros(batch, 5), atol=1e-5, rtol=0)


def test_each_object_has_its_own_head_block():
    torch.manual_seed(1)
    model = KeypointUNet([2, 3], n_keypoints=4, width=0.25).eval()
    x = torch.rand(1, 3, 32, 32)
    with torch.no_grad():
        a2, a3 = model(x, [2]), model(x, [3])
        model.head.weight[4:] += torch.randn_like(model.head.weight[4:])  # block of obj 3 only
        b2, b3 = model(x, [2]), model(x, [3])
    torch.testing.assert_close(a2, b2, rtol=0, atol=0)
    assert (a3 - b3).abs().max() > 1e-3


def test_mixed_batch_equals_single_images(net):
    x = torch.rand(4, 3, 32, 32)
    ids = torch.tensor([7, 1, 1, 4])
    with torch.no_grad():
        batch = net(x, ids)
        single = torch.cat([net(x[i:i + 1], ids[i:i + 1]) for i in range(4)])
    torch.testing.assert_close(batch, single, atol=1e-5, rtol=1e-5)


def test_bad_inputs(net):
    with pytest.raises(ValueError, match=r"obj_ids: unknown object ids \[2\]"):
        net(torch.rand(1, 3, 32, 32), [2])
    with pytest.raises(ShapeError, match="multiple of 32"):
        net(torch.rand(1, 3, 40, 40), [1])
    with pytest.raises(ShapeError, match="square"):
        net(torch.rand(1, 3, 32, 64), [1])
    with pytest.raises(ShapeError, match="images"):
        net(torch.rand(1, 4, 32, 32), [1])
    with pytest.raises(ShapeError, match="obj_ids: expected one id per image"):
        net(torch.rand(3, 3, 32, 32), [1, 4])
    with pytest.raises(ValueError, match="obj_ids"):
        KeypointUNet([1, 1])
    with pytest.raises(ValueError, match="width"):
        KeypointUNet([1], width=0)


def _torchvision_style_state(width: float = 1.0) -> dict:
    torch.manual_seed(3)
    enc = ResNet18Encoder(width)
    for p in enc.parameters():
        p.data.normal_()
    state = dict(enc.state_dict())
    state["fc.weight"] = torch.zeros(1000, 512)
    state["fc.bias"] = torch.zeros(1000)
    return state


def test_imagenet_weights_load_from_local_file(tmp_path):
    state = _torchvision_style_state()
    path = tmp_path / "resnet18.pth"
    torch.save({f"module.{k}": v for k, v in state.items()}, path)  # a DataParallel prefix is stripped
    model = load_imagenet_weights(KeypointUNet([1], 16, width=1.0), path)
    own = model.encoder.state_dict()
    for k, v in own.items():
        assert torch.equal(v, state[k]), k
    assert "layer2.0.downsample.0.weight" in own and "layer4.1.bn2.running_var" in own


def test_imagenet_weights_errors(tmp_path):
    state = _torchvision_style_state()
    with pytest.raises(FileNotFoundError, match="no file"):
        load_imagenet_weights(KeypointUNet([1], 4, width=1.0), tmp_path / "missing.pth")
    torch.save(state, tmp_path / "w.pth")
    with pytest.raises(ValueError, match="width=0.5.*only width=1"):
        load_imagenet_weights(KeypointUNet([1], 4, width=0.5), tmp_path / "w.pth")
    del state["layer3.1.conv2.weight"]
    torch.save(state, tmp_path / "partial.pth")
    with pytest.raises(ValueError, match=r"missing \['layer3.1.conv2.weight'\]"):
        load_imagenet_weights(KeypointUNet([1], 4, width=1.0), tmp_path / "partial.pth")
    (tmp_path / "junk.pth").write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="junk.pth"):
        load_imagenet_weights(KeypointUNet([1], 4, width=1.0), tmp_path / "junk.pth")


def _random_log_heatmaps(shape, generator=None, dtype=torch.float32):
    logits = torch.randn(*shape, generator=generator, dtype=dtype)
    return torch.log_softmax(logits.flatten(-2), -1).reshape(shape)


@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_loss_of_uniform_prediction_is_log_pixels(dtype):
    target = torch.softmax(torch.randn(3, 6, 64, dtype=dtype), -1).reshape(3, 6, 8, 8)
    uniform = torch.full((3, 6, 8, 8), -math.log(64.0), dtype=dtype)
    assert float(heatmap_loss(uniform, target)) == pytest.approx(6 * math.log(64.0), rel=1e-6)


def test_loss_is_smallest_at_the_target_and_equals_its_entropy():
    g = torch.Generator().manual_seed(0)
    logits = 3 * torch.randn(2, 4, 100, generator=g, dtype=torch.float64)
    target = torch.softmax(logits, -1).reshape(2, 4, 10, 10)
    entropy = float(-(target * target.log()).sum((-2, -1)).sum(-1).mean())
    at_target = float(heatmap_loss(target.log(), target))
    assert at_target == pytest.approx(entropy, rel=1e-12)
    for _ in range(5):  # Gibbs' inequality: every other distribution costs more
        other = _random_log_heatmaps((2, 4, 10, 10), g, torch.float64)
        assert float(heatmap_loss(other, target)) > at_target


def test_loss_gradient_is_softmax_minus_target():
    g = torch.Generator().manual_seed(1)
    B, N, r = 3, 2, 4
    logits = torch.randn(B, N, r * r, generator=g, dtype=torch.float64, requires_grad=True)
    target = torch.softmax(torch.randn(B, N, r * r, generator=g, dtype=torch.float64), -1)
    log_h = torch.log_softmax(logits, -1).reshape(B, N, r, r)
    heatmap_loss(log_h, target.reshape(B, N, r, r)).backward()
    want = (torch.softmax(logits.detach(), -1) - target) / B
    torch.testing.assert_close(logits.grad, want)
    assert torch.autograd.gradcheck(
        lambda z: heatmap_loss(torch.log_softmax(z, -1).reshape(B, N, r, r), target.reshape(B, N, r, r)),
        (logits.detach().clone().requires_grad_(),))


@pytest.mark.parametrize("batch", BATCH_SHAPES)
def test_cross_entropy_batch_shapes(batch):
    log_h = _random_log_heatmaps((*batch, 3, 5, 5))
    target = torch.softmax(torch.randn(*batch, 3, 25), -1).reshape(*batch, 3, 5, 5)
    ce = heatmap_cross_entropy(log_h, target)
    assert ce.shape == (*batch, 3)
    assert bool((ce > 0).all())


def test_loss_ignores_minus_inf_where_target_is_zero():
    log_h = torch.full((1, 1, 4, 4), -math.inf)
    log_h[0, 0, 1, 2] = 0.0
    target = torch.zeros(1, 1, 4, 4)
    target[0, 0, 1, 2] = 1.0
    assert float(heatmap_loss(log_h, target)) == 0.0


def test_loss_shape_errors():
    with pytest.raises(ShapeError, match="target"):
        heatmap_loss(torch.zeros(2, 3, 4, 4), torch.zeros(2, 3, 4, 5))
    with pytest.raises(ShapeError, match=r"log_heatmaps: expected shape \(B, N, r, r\)"):
        heatmap_loss(torch.zeros(3, 4, 4), torch.zeros(3, 4, 4))


@pytest.mark.parametrize("batch", BATCH_SHAPES)
def test_predict_batch_shapes(net, batch):
    images = torch.rand(*batch, 3, 32, 32)
    ids = torch.full(batch, 4, dtype=torch.long) if batch else 4
    out = predict_log_heatmaps(net, images, ids, batch_size=2)
    assert out.shape == (*batch, 5, 32, 32)
    with torch.no_grad():
        want = net(images.reshape(-1, 3, 32, 32), 4)
    torch.testing.assert_close(out.reshape(-1, 5, 32, 32), want, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_predict_dtypes_numpy_and_mode(dtype):
    torch.manual_seed(2)
    model = KeypointUNet([1], n_keypoints=3, width=0.25)
    model.train()
    x = torch.rand(2, 3, 32, 32, dtype=dtype)
    out = predict_log_heatmaps(model, x.numpy(), 1)
    assert out.dtype == torch.float32 and model.training  # the caller's mode is restored
    again = predict_log_heatmaps(model, x.float(), np.array([1, 1]))
    torch.testing.assert_close(out, again, atol=1e-5, rtol=1e-5)


def test_predict_errors(net):
    with pytest.raises(ValueError, match="uint8"):
        predict_log_heatmaps(net, torch.zeros(1, 3, 32, 32, dtype=torch.uint8), 1)
    bad = torch.rand(1, 3, 32, 32)
    bad[0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="images: must be finite"):
        predict_log_heatmaps(net, bad, 1)
    with pytest.raises(ShapeError, match="obj_ids"):
        predict_log_heatmaps(net, torch.rand(2, 3, 32, 32), [1, 4, 7])


def test_loss_from_logits_equals_eq7_on_the_log_heatmaps_with_the_same_gradient():
    torch.manual_seed(0)
    net = KeypointUNet([1, 2], n_keypoints=3, width=0.125)
    images, ids = torch.rand(4, 3, 32, 32), torch.tensor([1, 2, 2, 1])
    target = torch.softmax(torch.randn(4, 3, 32 * 32) * 3, -1).reshape(4, 3, 32, 32)
    logits = net.logits(images, ids)
    log_h = torch.log_softmax(logits.reshape(4, 3, -1), -1).reshape(4, 3, 32, 32)
    assert torch.equal(log_h, net(images, ids))
    fast = heatmap_loss_from_logits(logits, target)
    grads_fast = torch.autograd.grad(fast, list(net.parameters()))
    ref = heatmap_loss(net(images, ids), target)
    grads_ref = torch.autograd.grad(ref, list(net.parameters()))
    assert torch.isclose(fast, ref, rtol=1e-6)
    assert all(torch.allclose(a, b, rtol=1e-4, atol=1e-6) for a, b in zip(grads_fast, grads_ref))
    one_hot = torch.zeros_like(target).reshape(4, 3, -1)
    one_hot[..., 5] = 1.0  # a target with zeros (sigma = 0): still finite and equal
    one_hot = one_hot.reshape(target.shape)
    assert torch.isclose(heatmap_loss_from_logits(logits, one_hot), heatmap_loss(net(images, ids), one_hot))
    with pytest.raises(ShapeError, match="target"):
        heatmap_loss_from_logits(logits, target[:, :2])
