"""The keypoint network: a U-Net with a ResNet-18 encoder that maps a crop to N log-heatmaps.

The scheme (paper, section 3.2 and the experiments; the layout of usuyama/pytorch-unet):

```
image (B, 3, r, r) in [0, 1] ──► ImageNet normalisation
   │
   ├─ full-resolution branch: conv3x3 ─ conv3x3 ─────────────────────────────────┐ (r)
   └─ ResNet-18 encoder                                                          │
        conv7x7/2 + BN + ReLU ──────── level 0  (r/2,  64 w) ── 1x1 ──────────┐  │
        maxpool + layer1 ────────────── level 1  (r/4,  64 w) ── 1x1 ───────┐  │  │
        layer2 ──────────────────────── level 2  (r/8,  128 w) ── 1x1 ───┐  │  │  │
        layer3 ──────────────────────── level 3  (r/16, 256 w) ── 1x1 ─┐ │  │  │  │
        layer4 ── 1x1 ───────────────── level 4  (r/32, 512 w)         │ │  │  │  │
   decoder: x2 bilinear, concat the skip, conv3x3 + ReLU, four times ◄─┘─┘──┘──┘  │
            x2 bilinear, concat the full-resolution branch, conv3x3 + ReLU ◄──────┘
   head: 1x1 conv to n_objects * N channels; the block of the crop's object is kept
   log-softmax over the r * r pixels of each channel ──► log p(k_i | I), (B, N, r, r)
```

One network serves every object: the trunk is shared and the 1x1 head holds one block of
``N`` channels per object (``obj_ids[j]`` owns channels ``j*N ... j*N + N - 1``), so an
object's heatmaps are a softmax over pixels of its own block only. The ResNet-18 is written
in plain torch with torchvision's module names (``conv1``, ``bn1``, ``layer1.0.conv1``,
``layer2.0.downsample.0``, ...), so an ImageNet ``state_dict`` of torchvision's ``resnet18``
saved to a local file loads into ``model.encoder`` unchanged (:func:`load_imagenet_weights`;
nothing is ever downloaded).

``width`` multiplies every channel count (``width=1`` is the paper's network: 17.8 M
parameters with five objects, 71 MB in float32); ``width=0.5`` has a quarter of the parameters
and of the multiply-adds (4.5 M, 18 MB) and ``width=0.25`` a sixteenth (1.1 M, 4.5 MB), which is
what makes training on two CPU cores feasible (the shipped model is ``width=0.5`` at 64 x 64,
trained with bfloat16 autocast; see ``data/models/README.md``). ImageNet weights exist only for
``width=1``.

The loss is Eq. 7: the sum over the N keypoints of the cross-entropy between the Gaussian
target heatmap ``N(k_i, sigma)`` and the predicted heatmap, averaged over the batch
(:func:`heatmap_loss`). Its minimum is the entropy of the targets, not zero.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from kipode._checks import ShapeError, as_tensor, check_finite, check_shape, flatten_batch_dims

__all__ = [
    "KeypointUNet",
    "ResNet18Encoder",
    "ObjectIndex",
    "load_imagenet_weights",
    "heatmap_cross_entropy",
    "heatmap_loss",
    "heatmap_loss_from_logits",
    "predict_log_heatmaps",
    "count_parameters",
]

# ImageNet statistics (torchvision's), applied inside the model so inputs are plain [0, 1] RGB.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# Encoder levels are at /2 ... /32: the crop side must be a multiple of this.
STRIDE = 32


def _channels(base: int, width: float) -> int:
    """A channel count scaled by ``width``, at least 4."""
    return max(4, int(round(base * width)))


class _BasicBlock(nn.Module):
    """ResNet's basic block: two 3x3 convolutions with batch norm and an identity shortcut."""

    def __init__(self, c_in: int, c_out: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.downsample = None
        if stride != 1 or c_in != c_out:
            # torchvision's names: downsample.0 is the 1x1 conv, downsample.1 its batch norm.
            self.downsample = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False),
                                            nn.BatchNorm2d(c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet18Encoder(nn.Module):
    """ResNet-18 without its classifier, returning the five feature levels a U-Net needs.

    Module names follow torchvision's ``resnet18`` so its ``state_dict`` loads unchanged.

    Args:
        width: channel multiplier (1.0 is ResNet-18: 64, 128, 256, 512 channels).

    Shape:
        input ``(B, 3, H, W)`` (normalised), output five tensors at ``/2, /4, /8, /16, /32``
        with ``channels`` channels.

    Example:
        >>> enc = ResNet18Encoder(width=0.25)
        >>> [tuple(f.shape) for f in enc(torch.zeros(1, 3, 64, 64))]
        [(1, 16, 32, 32), (1, 16, 16, 16), (1, 32, 8, 8), (1, 64, 4, 4), (1, 128, 2, 2)]
    """

    def __init__(self, width: float = 1.0):
        super().__init__()
        c = [_channels(b, width) for b in (64, 64, 128, 256, 512)]
        self.channels = tuple(c)
        self.conv1 = nn.Conv2d(3, c[0], 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(c[0])
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = nn.Sequential(_BasicBlock(c[0], c[1], 1), _BasicBlock(c[1], c[1], 1))
        self.layer2 = nn.Sequential(_BasicBlock(c[1], c[2], 2), _BasicBlock(c[2], c[2], 1))
        self.layer3 = nn.Sequential(_BasicBlock(c[2], c[3], 2), _BasicBlock(c[3], c[3], 1))
        self.layer4 = nn.Sequential(_BasicBlock(c[3], c[4], 2), _BasicBlock(c[4], c[4], 1))
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        for m in self.modules():
            if isinstance(m, _BasicBlock):
                # Each residual branch starts as zero, so the untrained net is close to identity maps.
                nn.init.zeros_(m.bn2.weight)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        f0 = self.relu(self.bn1(self.conv1(x)))  # (B, c0, r/2, r/2)
        f1 = self.layer1(self.maxpool(f0))  # (B, c1, r/4, r/4)
        f2 = self.layer2(f1)  # (B, c2, r/8, r/8)
        f3 = self.layer3(f2)  # (B, c3, r/16, r/16)
        f4 = self.layer4(f3)  # (B, c4, r/32, r/32)
        return [f0, f1, f2, f3, f4]


def _upsample2(x: torch.Tensor) -> torch.Tensor:
    """Bilinear x2 upsampling (align_corners=True, as the reference U-Net)."""
    return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)


def _conv_relu(c_in: int, c_out: int, kernel: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, kernel, padding=kernel // 2), nn.ReLU(inplace=True))


class ObjectIndex(nn.Module):
    """The position of each BOP object id in a network's list of objects (its head block, its row
    of a one-hot code), as a look-up table that moves with the network's device.

    Args:
        obj_ids: the ids the network serves, in order (small non-negative ints, as in BOP).

    Shape:
        ``forward(obj_ids)``: ids of any shape -> ``int64`` positions of the same shape; a
        ``ValueError`` names the ids the network does not serve.

    Example:
        >>> ObjectIndex([3, 7])([7, 3, 7])
        tensor([1, 0, 1])
    """

    def __init__(self, obj_ids: Sequence[int]):
        super().__init__()
        self.obj_ids = tuple(int(i) for i in obj_ids)
        if not self.obj_ids or min(self.obj_ids) < 0 or len(set(self.obj_ids)) != len(self.obj_ids):
            raise ValueError(f"obj_ids: need non-negative ids without repeats, got {list(self.obj_ids)}")
        table = torch.full((max(self.obj_ids) + 1,), -1, dtype=torch.long)
        table[torch.tensor(self.obj_ids)] = torch.arange(len(self.obj_ids))
        self.register_buffer("table", table, persistent=False)

    def for_batch(self, images: torch.Tensor, obj_ids) -> torch.Tensor:
        """Check a batch of crops ``(B, 3, r, r)`` (square, ``r`` a multiple of :data:`STRIDE`) and its
        object ids (one per image, or one for all); return each image's position ``(B,)``.

        Raises:
            ShapeError: naming ``images`` or ``obj_ids``.
        """
        check_shape(images, (None, 3, None, None), "images")
        B, _, H, W = images.shape
        if H != W or H % STRIDE != 0:
            raise ShapeError(f"images: crops must be square with a side that is a multiple of {STRIDE}, "
                             f"got {H} x {W}")
        rows = self(obj_ids).reshape(-1)
        if rows.numel() == 1 and B != 1:
            rows = rows.expand(B)
        if rows.numel() != B:
            raise ShapeError(f"obj_ids: expected one id per image ({B}), got {rows.numel()}")
        return rows

    def forward(self, obj_ids) -> torch.Tensor:
        ids = as_tensor(obj_ids, "obj_ids").to(device=self.table.device)
        if ids.is_floating_point() or ids.dtype == torch.bool:
            raise ValueError(f"obj_ids: must be integers, got dtype {ids.dtype}")
        ids = ids.long()
        known = (ids >= 0) & (ids < self.table.numel())
        blocks = torch.where(known, self.table[ids.clamp(0, self.table.numel() - 1)], -1)
        if bool((blocks < 0).any()):
            bad = sorted({int(i) for i in ids[blocks < 0].tolist()})
            raise ValueError(f"obj_ids: unknown object ids {bad}; this model serves {list(self.obj_ids)}")
        return blocks


class KeypointUNet(nn.Module):
    """The Ki-Pode keypoint network: ResNet-18 U-Net with one N-channel log-softmax head per object.

    Args:
        obj_ids: the BOP object ids the network serves, in head-block order.
        n_keypoints: N, keypoints per object (paper: 16).
        width: channel multiplier of encoder and decoder (1.0 is the paper's network).

    Shape:
        ``forward(images, obj_ids)``: images ``(B, 3, r, r)`` RGB in ``[0, 1]`` with ``r`` a
        multiple of 32, obj_ids ``(B,)`` BOP ids; returns log-heatmaps ``(B, N, r, r)``, each
        channel a log-softmax over its ``r * r`` pixels (``log_heatmaps[b, i, v, u]``).

    Example:
        >>> net = KeypointUNet([1, 2], n_keypoints=4, width=0.25)
        >>> out = net(torch.rand(2, 3, 32, 32), torch.tensor([2, 1]))
        >>> tuple(out.shape), round(float(out[0, 0].exp().sum().detach()), 4)
        ((2, 4, 32, 32), 1.0)
    """

    #: The method its checkpoints name (``meta["method"]``; :data:`kipode.checkpoint.NETWORKS`).
    method = "kipode"
    #: What a checkpoint's metadata holds for this network besides its objects, crop size and width.
    REQUIRED_META = ("keypoints", "n_keypoints")

    def __init__(self, obj_ids: Sequence[int], n_keypoints: int = 16, *, width: float = 1.0):
        super().__init__()
        obj_ids = [int(i) for i in obj_ids]
        if len(obj_ids) == 0 or len(set(obj_ids)) != len(obj_ids):
            raise ValueError(f"obj_ids: need at least one id and no repeats, got {obj_ids}")
        if not isinstance(n_keypoints, int) or n_keypoints < 1:
            raise ValueError(f"n_keypoints: must be a positive int, got {n_keypoints!r}")
        if not (isinstance(width, (int, float)) and 0.0 < width <= 4.0):
            raise ValueError(f"width: must be a channel multiplier in (0, 4], got {width!r}")
        self.obj_ids = tuple(obj_ids)
        self.n_keypoints = n_keypoints
        self.width = float(width)
        self.encoder = ResNet18Encoder(width)
        c0, c1, c2, c3, c4 = self.encoder.channels
        ch = lambda b: _channels(b, width)  # noqa: E731
        # 1x1 convolutions on the skip connections.
        self.skip0 = _conv_relu(c0, c0, 1)
        self.skip1 = _conv_relu(c1, c1, 1)
        self.skip2 = _conv_relu(c2, c2, 1)
        self.skip3 = _conv_relu(c3, c3, 1)
        self.skip4 = _conv_relu(c4, c4, 1)
        # Decoder: upsample x2, concat the skip, 3x3 conv.
        self.up3 = _conv_relu(c4 + c3, ch(512), 3)  # to r/16
        self.up2 = _conv_relu(ch(512) + c2, ch(256), 3)  # to r/8
        self.up1 = _conv_relu(ch(256) + c1, ch(256), 3)  # to r/4
        self.up0 = _conv_relu(ch(256) + c0, ch(128), 3)  # to r/2
        # Full-resolution branch and the last fusion at r.
        self.full0 = _conv_relu(3, ch(64), 3)
        self.full1 = _conv_relu(ch(64), ch(64), 3)
        self.fuse = _conv_relu(ch(128) + ch(64), ch(64), 3)
        self.head = nn.Conv2d(ch(64), len(obj_ids) * n_keypoints, 1)
        nn.init.zeros_(self.head.bias)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.object_index = ObjectIndex(obj_ids)

    @classmethod
    def from_metadata(cls, meta: dict) -> KeypointUNet:
        """The untrained network a checkpoint's metadata describes (``objects``, ``n_keypoints``,
        ``width``)."""
        obj_ids = [int(o["obj_id"]) for o in meta["objects"]]
        return cls(obj_ids, int(meta["n_keypoints"]), width=float(meta["width"]))

    def architecture(self) -> dict:
        """What, besides the width, two checkpoints must share to hold the same network."""
        return {"n_keypoints": self.n_keypoints}

    def method_metadata(self, keypoints: dict | None) -> dict:
        """The metadata fields of this method: every object's ``(N, 3)`` keypoints (metres, as lists
        keyed by the obj_id's string) and ``n_keypoints``.

        Raises:
            ValueError: ``keypoints`` lacks an object of the network, or one has another shape.
        """
        keypoints = keypoints or {}
        missing = [i for i in self.obj_ids if i not in keypoints]
        if missing:
            raise ValueError(f"keypoints: no keypoints for object ids {missing}")
        kp = {}
        for i in self.obj_ids:
            k = torch.as_tensor(keypoints[i], dtype=torch.float64)
            if tuple(k.shape) != (self.n_keypoints, 3):
                raise ValueError(f"keypoints[{i}]: expected shape ({self.n_keypoints}, 3), "
                                 f"got {tuple(k.shape)}")
            kp[str(i)] = [[float(c) for c in row] for row in k.tolist()]
        return {"keypoints": kp, "n_keypoints": self.n_keypoints}

    def check_metadata(self, meta: dict) -> None:
        """Raise a ``ValueError`` unless ``meta`` has ``n_keypoints`` keypoints for every object."""
        kp = meta["keypoints"]
        bad = [i for i in self.obj_ids if str(i) not in kp or len(kp[str(i)]) != self.n_keypoints]
        if bad:
            raise ValueError(f"the metadata has no {self.n_keypoints} keypoints for objects {bad}")

    #: The loss curve's labels (:func:`kipode.viz_history.plot_history`'s keywords): its defaults.
    plot_labels: dict = {}

    def head_blocks(self, obj_ids) -> torch.Tensor:
        """The head block index of each object id; a ``ValueError`` names unknown ids.

        Example:
            >>> KeypointUNet([3, 7], n_keypoints=2, width=0.25).head_blocks([7, 3, 7])
            tensor([1, 0, 1])
        """
        return self.object_index(obj_ids)

    def forward(self, images: torch.Tensor, obj_ids) -> torch.Tensor:
        logits = self.logits(images, obj_ids)  # (B, N, r, r)
        B, N, H, W = logits.shape
        # log-softmax over the r*r pixels of each channel, in float32 even under mixed precision.
        return F.log_softmax(logits.float().reshape(B, N, H * W), dim=-1).reshape(B, N, H, W)

    def logits(self, images: torch.Tensor, obj_ids) -> torch.Tensor:
        """The head's scores before the log-softmax over pixels, ``(B, N, r, r)`` in the autocast
        dtype: what training feeds to :func:`heatmap_loss_from_logits` (Eq. 7 without a
        log-heatmap made and kept for the backward pass); ``forward`` is their log-softmax."""
        blocks = self.object_index.for_batch(images, obj_ids)  # (B,)
        B, _, H, W = images.shape
        x = (images - self.mean) / self.std
        f0, f1, f2, f3, f4 = self.encoder(x)
        full = self.full1(self.full0(x))  # (B, c64, r, r)
        up = _upsample2
        y = self.skip4(f4)  # (B, c512, r/32, r/32)
        y = self.up3(torch.cat([up(y), self.skip3(f3)], dim=1))  # (B, c512, r/16, r/16)
        y = self.up2(torch.cat([up(y), self.skip2(f2)], dim=1))  # (B, c256, r/8, r/8)
        y = self.up1(torch.cat([up(y), self.skip1(f1)], dim=1))  # (B, c256, r/4, r/4)
        y = self.up0(torch.cat([up(y), self.skip0(f0)], dim=1))  # (B, c128, r/2, r/2)
        y = self.fuse(torch.cat([up(y), full], dim=1))  # (B, c64, r, r)
        # Only the rows of the head that belong to each image's object are evaluated.
        N = self.n_keypoints
        weight = self.head.weight.view(len(self.obj_ids), N, -1)[blocks]  # (B, N, c64)
        bias = self.head.bias.view(len(self.obj_ids), N)[blocks]  # (B, N)
        return torch.einsum("bnc,bchw->bnhw", weight.to(y.dtype), y) + bias.to(y.dtype)[..., None, None]


def count_parameters(module: nn.Module) -> int:
    """Number of trainable parameters of ``module``.

    Example:
        >>> count_parameters(ResNet18Encoder(width=1.0))  # torchvision resnet18 less its fc layer
        11176512
    """
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def load_imagenet_weights(model: KeypointUNet, path: str | Path) -> KeypointUNet:
    """Load ImageNet weights of torchvision's ``resnet18`` from a local file into ``model.encoder``.

    The file is a ``state_dict`` saved with ``torch.save`` whose keys follow torchvision's naming
    (``conv1.weight``, ``bn1.running_mean``, ``layer1.0.conv1.weight``, ...; ``fc.*`` is ignored).
    A key prefix ``module.`` (DataParallel) is stripped. Nothing is downloaded.

    Args:
        model: a :class:`KeypointUNet` of ``width=1`` (ImageNet weights exist only for ResNet-18 itself).
        path: the ``.pth`` file.

    Returns:
        ``model``, with its encoder's weights replaced.

    Raises:
        FileNotFoundError: naming the file.
        ValueError: naming the file and the missing, unexpected or mis-shaped keys.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"ImageNet weights: no file at {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - any unpickling failure means a bad file
        raise ValueError(f"{path}: not a readable torch state_dict ({type(err).__name__}: {err})") from err
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"{path}: expected a dict of tensors with torchvision resnet18 keys")
    state = {k.removeprefix("module."): v for k, v in state.items()}
    state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    own = model.encoder.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    if missing or unexpected:
        raise ValueError(f"{path}: keys do not match torchvision's resnet18: missing {missing[:5]}"
                         f"{' ...' if len(missing) > 5 else ''}, unexpected {unexpected[:5]}"
                         f"{' ...' if len(unexpected) > 5 else ''}")
    wrong = [k for k in own if own[k].shape != state[k].shape]
    if wrong:
        k = wrong[0]
        raise ValueError(f"{path}: shape of {k} is {tuple(state[k].shape)}, the model (width={model.width}) "
                         f"needs {tuple(own[k].shape)}; ImageNet weights fit only width=1")
    model.encoder.load_state_dict(state)
    return model


def heatmap_cross_entropy(log_heatmaps, target) -> torch.Tensor:
    """Cross-entropy of each keypoint's target heatmap against a predicted log-heatmap.

    ``H(target_i, p_i) = -sum_{v,u} target_i[v, u] * log p_i[v, u]``, the summand of Eq. 7.

    Args:
        log_heatmaps: predicted log-probabilities, shape ``(*, N, r, r)``, each channel a
            log-softmax over its pixels.
        target: target heatmaps, shape ``(*, N, r, r)``, non-negative, each channel summing to 1.

    Returns:
        Cross-entropies in nats, shape ``(*, N)``.

    Example:
        >>> import math
        >>> uniform = torch.full((2, 4, 4), -math.log(16.0))
        >>> one_hot = torch.zeros(2, 4, 4); one_hot[:, 1, 2] = 1.0
        >>> heatmap_cross_entropy(uniform, one_hot)  # log(16) each
        tensor([2.7726, 2.7726])
    """
    log_heatmaps = as_tensor(log_heatmaps, "log_heatmaps")
    target = as_tensor(target, "target", dtype=log_heatmaps.dtype, device=log_heatmaps.device)
    check_shape(log_heatmaps, ("*", None, None, None), "log_heatmaps")
    if target.shape != log_heatmaps.shape:
        raise ShapeError(f"target: expected the shape of log_heatmaps {tuple(log_heatmaps.shape)}, "
                         f"got {tuple(target.shape)}")
    # A pixel with target 0 contributes 0 even where the prediction is -inf.
    prod = torch.where(target > 0, target * log_heatmaps, torch.zeros_like(log_heatmaps))
    return -prod.sum(dim=(-2, -1))


def heatmap_loss(log_heatmaps, target) -> torch.Tensor:
    """The training loss of Eq. 7: sum over keypoints of the heatmap cross-entropy, mean over the batch.

    Args:
        log_heatmaps: predicted log-heatmaps, shape ``(B, N, r, r)``.
        target: Gaussian target heatmaps (sigma = 1 px in the paper), shape ``(B, N, r, r)``.

    Returns:
        A scalar tensor in nats. Its minimum, reached when the prediction equals the target, is
        the targets' entropy (about ``N * log(2 pi e sigma^2)`` = 45.4 nats for N = 16, sigma = 1).

    Example:
        >>> import math
        >>> uniform = torch.full((3, 16, 8, 8), -math.log(64.0))
        >>> target = torch.softmax(torch.randn(3, 16, 64), -1).reshape(3, 16, 8, 8)
        >>> round(float(heatmap_loss(uniform, target)), 3) == round(16 * math.log(64.0), 3)
        True
    """
    ce = heatmap_cross_entropy(log_heatmaps, target)
    if ce.dim() != 2:
        raise ShapeError(f"log_heatmaps: expected shape (B, N, r, r), got {tuple(log_heatmaps.shape)}")
    return ce.sum(dim=-1).mean()


def heatmap_loss_from_logits(logits, target) -> torch.Tensor:
    """Eq. 7 from the head's scores: :func:`heatmap_loss` of ``log_softmax(logits)``, in one pass.

    With ``log p = logits - logsumexp(logits)`` over each channel's pixels,
    ``-sum target * log p = logsumexp(logits) * sum(target) - sum(target * logits)``: no
    ``(B, N, r, r)`` log-heatmap is made, and the backward pass is one softmax. Equal to
    :func:`heatmap_loss` up to float rounding (about 1e-6 relative); computed in float32.

    Args:
        logits: scores ``(B, N, r, r)`` (:meth:`KeypointUNet.logits`), finite.
        target: target heatmaps ``(B, N, r, r)``, non-negative, each channel summing to 1.

    Returns:
        A scalar tensor in nats.

    Example:
        >>> logits = torch.randn(2, 3, 8, 8)
        >>> target = torch.softmax(torch.randn(2, 3, 64), -1).reshape(2, 3, 8, 8)
        >>> log_h = torch.log_softmax(logits.reshape(2, 3, 64), -1).reshape(2, 3, 8, 8)
        >>> bool(torch.isclose(heatmap_loss_from_logits(logits, target), heatmap_loss(log_h, target)))
        True
    """
    logits = as_tensor(logits, "logits")
    check_shape(logits, (None, None, None, None), "logits")
    target = as_tensor(target, "target", dtype=torch.float32, device=logits.device)
    if target.shape != logits.shape:
        raise ShapeError(f"target: expected the shape of logits {tuple(logits.shape)}, "
                         f"got {tuple(target.shape)}")
    B, N = logits.shape[:2]
    flat = logits.float().reshape(B, N, -1)  # (B, N, r*r)
    t = target.reshape(B, N, -1)
    ce = torch.logsumexp(flat, dim=-1) * t.sum(dim=-1) - (t * flat).sum(dim=-1)  # (B, N)
    return ce.sum(dim=-1).mean()


@torch.no_grad()
def predict_log_heatmaps(model: KeypointUNet, images, obj_ids, *, batch_size: int = 64) -> torch.Tensor:
    """Run the network in evaluation mode on crops and return their log-heatmaps.

    Args:
        model: a :class:`KeypointUNet` (e.g. from :func:`kipode.checkpoint.load_model`).
        images: crops, RGB in ``[0, 1]``, shape ``(*, 3, r, r)``; numpy ``(..., 3, r, r)`` works too.
        obj_ids: BOP object id of each crop, an int (all the same) or shape ``(*,)``.
        batch_size: crops per forward pass (bounds memory).

    Returns:
        Log-heatmaps on the model's device, float32, shape ``(*, N, r, r)``, each channel a
        log-softmax over the ``r * r`` pixels.

    Example:
        >>> net = KeypointUNet([5], n_keypoints=3, width=0.25)
        >>> tuple(predict_log_heatmaps(net, torch.rand(2, 4, 3, 32, 32), 5).shape)
        (2, 4, 3, 32, 32)
    """
    images = as_tensor(images, "images")
    if not images.is_floating_point():
        raise ValueError(f"images: expected float RGB in [0, 1], got dtype {images.dtype} "
                         "(divide uint8 images by 255)")
    check_shape(images, ("*", 3, None, None), "images")
    check_finite(images, "images")
    if not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size: must be a positive int, got {batch_size!r}")
    flat, batch_shape = flatten_batch_dims(images, end_dim=-4)  # (B, 3, r, r)
    ids = as_tensor(obj_ids, "obj_ids")
    if ids.dim() == 0:
        ids = ids.expand(flat.shape[0])
    else:
        if tuple(ids.shape) != tuple(batch_shape):
            raise ShapeError(f"obj_ids: expected an int or shape {tuple(batch_shape)}, "
                             f"got {tuple(ids.shape)}")
        ids = ids.reshape(-1)
    device = next(model.parameters()).device
    was_training = model.training
    model.eval()
    try:
        outs = [model(flat[i:i + batch_size].to(device=device, dtype=torch.float32), ids[i:i + batch_size])
                for i in range(0, flat.shape[0], batch_size)]
    finally:
        model.train(was_training)
    if not outs:
        r = images.shape[-1]
        return torch.zeros(*batch_shape, model.n_keypoints, r, r, device=device)
    out = torch.cat(outs)  # (B, N, r, r)
    return out.reshape(*batch_shape, *out.shape[1:])



