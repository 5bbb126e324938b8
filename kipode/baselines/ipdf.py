"""IPDF, the implicit pose distribution of Murphy et al. (ICML 2021), on kipode's data, grid and metric.

Ki-Pode never models the rotation directly: its network predicts where N keypoints fall in the
crop, and the camera model turns the heatmaps into a density over poses (Eq. 6). IPDF models
the density itself: a network ``f(I, R)`` scores any rotation ``R`` for an image ``I``, and the
density is ``p(R | I) = exp f(I, R) / Z(I)``, with ``Z`` a sum over an equivolumetric grid.

The scheme (IPDF's paper, section 3, with kipode's pieces):

```
crop (B, 3, r, r) ─► ImageNet normalisation ─► ResNet-18 encoder (kipode's, same width) ─► level 4
   ─► global average pool (B, C) ─┬─ concat one-hot of the object ─► Linear ─► a (B, H)
rotation query R (Q, 3, 3) ─► flatten (9) ─► positional encoding (9 (1 + 2L)) ─► Linear ─► b (Q, H)
   a[b] + b[q] ─► ReLU ─► (Linear H x H ─► ReLU) x (layers - 1) ─► Linear ─► f(I, R_q), (B, Q)
```

* **Which rotation.** The network sees pixels, so it predicts the rotation the crop shows:
  ``view_R_obj = view_R_cam @ cam_R_obj``, with ``view_R_cam`` the virtual camera that looks
  through the crop's centre (:func:`kipode.camera.crop_view_rotation`). That undoes the crop's
  in-plane rotation (the training augmentation) and the perspective turn of an object away from
  the image centre, which Ki-Pode gets for free from the crop's intrinsics in Eq. 6.
* **Training** (IPDF's recipe): the queries of each step are the true rotation and the ``M``
  rotations of kipode's HEALPix grid at ``queries_recursion`` (4 608 at recursion 2, IPDF's
  4 096 in spirit), all turned by one random rotation drawn that step, so the grid never stays
  put; the loss is the cross-entropy of the softmax over the ``M + 1`` queries with the truth as
  the class, reported as the negative log density of the truth w.r.t. the SO(3) measure of
  volume ``pi**2`` (:func:`query_loss`), the quantity meanLL averages.
* **Evaluation**: ``f`` on every cell of kipode's HEALPix grid at ``recursion`` (turned into the
  crop's view), normalised with the cell volume ``pi**2 / M``
  (:meth:`kipode.distribution.RotationDistribution.from_log_density`), so that every metric,
  plot and the explorer read an IPDF distribution as they read Ki-Pode's
  (:func:`predict_distributions`, :func:`evaluate_ipdf`).

The grid, the crops, the data and the metric are kipode's own; nothing here is IPDF's code.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Iterable, Mapping, Sequence

import torch
from torch import nn

from kipode._checks import ShapeError, as_tensor, check_shape
from kipode.camera import crop_view_rotation
from kipode.distribution import LOG_UNIFORM, RotationDistribution
from kipode.metrics import DEFAULT_LEVELS, EvaluationResult, ObjectResult
from kipode.model import IMAGENET_MEAN, IMAGENET_STD, ObjectIndex, ResNet18Encoder
from kipode.so3 import check_recursion, healpix_grid, random_rotations

__all__ = [
    "METHOD",
    "IPDF",
    "positional_encoding",
    "training_queries",
    "query_loss",
    "batch_loss",
    "predict_distributions",
    "evaluate_ipdf",
    "MAX_DENSE_RECURSION",
]

#: The ``method`` a checkpoint, a config and an evaluation's JSON name IPDF by.
METHOD = "ipdf"
#: IPDF is evaluated densely on the whole grid; above this recursion that is too slow on a CPU.
MAX_DENSE_RECURSION = 4


def positional_encoding(R: torch.Tensor, frequencies: int) -> torch.Tensor:
    """IPDF's encoding of a rotation: its flattened matrix and sines and cosines of it.

    Args:
        R: ``(*, 3, 3)`` rotation matrices.
        frequencies: ``L``; the entries ``x`` are joined by ``sin(2**l pi x)`` and
            ``cos(2**l pi x)`` for ``l = 0 .. L-1`` (``L = 0``: the flattened matrix alone).

    Returns:
        ``(*, 9 (1 + 2 L))``, dtype of ``R``.

    Example:
        >>> positional_encoding(torch.eye(3), 2).shape
        torch.Size([45])
    """
    check_shape(R, ("*", 3, 3), "R")
    x = R.flatten(-2)  # (*, 9)
    parts = [x]
    for level in range(int(frequencies)):
        arg = (2.0**level * math.pi) * x
        parts += [torch.sin(arg), torch.cos(arg)]
    return torch.cat(parts, dim=-1)


class IPDF(nn.Module):
    """The implicit pose distribution network: an image encoder and an MLP over rotation queries.

    Args:
        obj_ids: the BOP object ids served (one network for all, the object as a one-hot code).
        width: channel multiplier of the ResNet-18 encoder (kipode's U-Net encoder's, so the
            comparison is about the output, not the backbone).
        hidden: units per MLP layer (IPDF: 256).
        layers: hidden layers of the MLP, the first being the sum of the image's and the
            query's projections (IPDF: 4).
        frequencies: ``L`` of the positional encoding (:func:`positional_encoding`).

    Shape:
        ``forward(images, obj_ids, queries)``: images ``(B, 3, r, r)`` RGB in ``[0, 1]`` (``r`` a
        multiple of 32), obj_ids ``(B,)``, queries ``(Q, 3, 3)`` shared by the batch or
        ``(B, Q, 3, 3)`` per image (rotations ``view_R_obj``); returns the unnormalised log
        densities ``f(I, R)`` ``(B, Q)``.

    Example:
        >>> net = IPDF([1, 2], width=0.25, hidden=32, layers=2)
        >>> net(torch.rand(2, 3, 32, 32), torch.tensor([2, 1]), torch.eye(3)[None]).shape
        torch.Size([2, 1])
    """

    method = METHOD

    def __init__(self, obj_ids: Sequence[int], *, width: float = 0.5, hidden: int = 256, layers: int = 4,
                 frequencies: int = 3):
        super().__init__()
        for name, v, low in (("hidden", hidden, 1), ("layers", layers, 1), ("frequencies", frequencies, 0)):
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise ValueError(f"{name}: must be an int >= {low}, got {v!r}")
        if not (isinstance(width, (int, float)) and 0.0 < width <= 4.0):
            raise ValueError(f"width: must be a channel multiplier in (0, 4], got {width!r}")
        self.object_index = ObjectIndex(obj_ids)
        self.obj_ids = self.object_index.obj_ids
        self.width, self.hidden, self.layers, self.frequencies = float(width), hidden, layers, frequencies
        self.encoder = ResNet18Encoder(width)
        c = self.encoder.channels[-1]
        self.image_proj = nn.Linear(c + len(self.obj_ids), hidden)
        self.rotation_proj = nn.Linear(9 * (1 + 2 * frequencies), hidden, bias=False)
        mlp: list[nn.Module] = [nn.ReLU()]
        for _ in range(layers - 1):
            mlp += [nn.Linear(hidden, hidden), nn.ReLU()]
        mlp.append(nn.Linear(hidden, 1))
        self.mlp = nn.Sequential(*mlp)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    #: What a checkpoint's metadata holds for this network besides its objects, crop size and width.
    REQUIRED_META = ("ipdf",)
    #: The loss curve's labels (:func:`kipode.viz_history.plot_history`'s keywords).
    plot_labels = {"title": "kipode IPDF training", "loss_label": "IPDF query loss (nats)"}

    def config(self) -> dict:
        """The constructor's keywords besides ``obj_ids`` (stored in a checkpoint's metadata)."""
        return {"width": self.width, "hidden": self.hidden, "layers": self.layers,
                "frequencies": self.frequencies}

    @classmethod
    def from_metadata(cls, meta: dict) -> IPDF:
        """The untrained network a checkpoint's metadata describes (``objects``, ``ipdf``, ``width``)."""
        obj_ids = [int(o["obj_id"]) for o in meta["objects"]]
        return cls(obj_ids, **dict(meta["ipdf"], width=float(meta["width"])))

    def architecture(self) -> dict:
        """What, besides the width, two checkpoints must share to hold the same network."""
        return {"ipdf": self.config()}

    def method_metadata(self, keypoints: dict | None = None) -> dict:
        """The metadata fields of this method: the MLP's options under ``"ipdf"`` (no keypoints)."""
        return {"ipdf": self.config()}

    def check_metadata(self, meta: dict) -> None:
        """Nothing beyond what :meth:`from_metadata` reads."""

    def image_features(self, images: torch.Tensor, obj_ids) -> torch.Tensor:
        """The image's half of the first layer, ``(B, hidden)``, for images ``(B, 3, r, r)``."""
        rows = self.object_index.for_batch(images, obj_ids)  # (B,)
        feat = self.encoder((images - self.mean) / self.std)[-1].mean(dim=(-2, -1))  # (B, C)
        one_hot = nn.functional.one_hot(rows, len(self.obj_ids)).to(feat.dtype)  # (B, n_objects)
        return self.image_proj(torch.cat([feat, one_hot], dim=1))  # (B, hidden)

    def scores(self, features: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
        """``f(I, R)`` ``(B, Q)`` from :meth:`image_features` ``(B, hidden)`` and queries
        ``(Q, 3, 3)`` (shared) or ``(B, Q, 3, 3)``."""
        q = self.rotation_proj(positional_encoding(queries.to(features.dtype), self.frequencies))
        h = features[:, None, :] + q  # (B, Q, hidden): (Q, hidden) broadcasts over the batch
        return self.mlp(h).squeeze(-1)  # (B, Q)

    def forward(self, images: torch.Tensor, obj_ids, queries: torch.Tensor) -> torch.Tensor:
        queries = as_tensor(queries, "queries")
        check_shape(queries, ("*", 3, 3), "queries")
        if queries.dim() == 4 and queries.shape[0] != images.shape[0]:
            raise ShapeError(f"queries: per-image queries need {images.shape[0]} rows, "
                             f"got {queries.shape[0]}")
        if queries.dim() not in (3, 4):
            raise ShapeError(f"queries: expected (Q, 3, 3) or (B, Q, 3, 3), got {tuple(queries.shape)}")
        return self.scores(self.image_features(images, obj_ids), queries)


# ----------------------------------------------------------------------------- training


def training_queries(R_view: torch.Tensor, recursion: int, *, generator: torch.Generator | None = None
                     ) -> torch.Tensor:
    """One step's queries: each image's true rotation first, then a randomly turned HEALPix grid.

    Args:
        R_view: ``(B, 3, 3)`` the true rotations ``view_R_obj``.
        recursion: level of the grid (``72 * 8**recursion`` rotations, shared by the batch).
        generator: for the random turn (default: torch's global generator, which a resumed
            training run restores).

    Returns:
        ``(B, 1 + M, 3, 3)``: ``[:, 0]`` is ``R_view``, ``[:, 1:]`` the turned grid (dtype of ``R_view``).
    """
    check_shape(R_view, (None, 3, 3), "R_view")
    grid = healpix_grid(check_recursion(recursion), dtype=R_view.dtype, device=R_view.device)
    turn = random_rotations(1, generator=generator, dtype=R_view.dtype).to(R_view.device)[0]
    turned = (turn @ grid).expand(R_view.shape[0], -1, -1, -1)  # (B, M, 3, 3)
    return torch.cat([R_view[:, None], turned], dim=1)


def query_loss(scores: torch.Tensor) -> torch.Tensor:
    """IPDF's loss: the negative log density of the truth (query 0) among ``Q`` equal-volume queries.

    The softmax over the queries puts mass ``softmax(f)_0`` on the truth's cell of volume
    ``pi**2 / Q``, a log density ``log softmax(f)_0 + log(Q / pi**2)`` w.r.t. the SO(3) measure
    of volume ``pi**2``: the loss is its negative mean over the batch, so ``-loss`` reads like a
    meanLL (uniform scores: ``-log(pi**2) = -2.29``).

    Args:
        scores: ``(B, Q)`` unnormalised log densities, the truth in column 0.

    Returns:
        A scalar, nats.

    Example:
        >>> round(float(query_loss(torch.zeros(4, 577))), 4)
        2.2895
    """
    check_shape(scores, (None, None), "scores")
    log_p = torch.log_softmax(scores.float(), dim=-1)[:, 0]  # (B,)
    return -(log_p + (math.log(scores.shape[1]) + LOG_UNIFORM)).mean()


def batch_loss(model: nn.Module, images: torch.Tensor, batch: Mapping, *, queries_recursion: int
               ) -> torch.Tensor:
    """The training loss of one batch: view rotations, the step's queries, the scores, the loss.

    Args:
        model: an :class:`IPDF`, or a wrapper that calls it (``DistributedDataParallel``).
        images: ``(B, 3, r, r)`` on the model's device.
        batch: collated crops with ``"obj_id"`` ``(B,)``, ``"K"`` ``(B, 3, 3)`` crop intrinsics and
            ``"R"`` ``(B, 3, 3)`` ``cam_R_obj``.
        queries_recursion: level of the query grid.

    Returns:
        :func:`query_loss` of the batch.
    """
    device = images.device
    K = batch["K"].to(device, torch.float64)
    R = batch["R"].to(device, torch.float64)
    R_view = (crop_view_rotation(K, images.shape[-1]) @ R).float()  # (B, 3, 3)
    queries = training_queries(R_view, queries_recursion)  # (B, 1 + M, 3, 3)
    return query_loss(model(images, batch["obj_id"].to(device), queries))


# ----------------------------------------------------------------------------- inference and evaluation


@torch.no_grad()
def predict_distributions(model: IPDF, images, obj_ids, K, *, recursion: int = 3, batch_size: int = 16,
                          chunk: int = 8192) -> list[RotationDistribution]:
    """IPDF's rotation distribution of each crop on kipode's HEALPix grid (camera-frame rotations).

    Cell ``j`` of the grid is the rotation ``cam_R_obj = G_j``; the network scores its view
    ``crop_view_rotation(K) @ G_j`` and the scores are normalised with the cell volume
    ``pi**2 / M`` (the view's turn keeps volumes, so the density is the same in both frames).

    Args:
        model: the network (put in evaluation mode here).
        images: ``(B, 3, r, r)`` crops, RGB in ``[0, 1]``.
        obj_ids: ``(B,)`` object ids.
        K: ``(B, 3, 3)`` the crops' intrinsics.
        recursion: level of the grid, at most :data:`MAX_DENSE_RECURSION`.
        batch_size: crops per encoder pass.
        chunk: grid rotations per MLP pass (bounds the memory: ``batch_size * chunk * hidden`` floats).

    Returns:
        One :class:`~kipode.distribution.RotationDistribution` per crop (float64, HEALPix grid).
    """
    s = check_recursion(recursion)
    if s > MAX_DENSE_RECURSION:
        raise ValueError(f"recursion: IPDF is scored on the whole grid, at most recursion "
                         f"{MAX_DENSE_RECURSION} ({72 * 8**MAX_DENSE_RECURSION} cells), got {s}")
    images = as_tensor(images, "images").float()
    K = as_tensor(K, "K", dtype=torch.float64)
    check_shape(K, (images.shape[0], 3, 3), "K")
    ids = as_tensor(obj_ids, "obj_ids").reshape(-1)
    model.eval()
    device = next(model.parameters()).device
    grid = healpix_grid(s, dtype=torch.float64)  # (M, 3, 3)
    out = []
    for b0 in range(0, images.shape[0], batch_size):
        sl = slice(b0, b0 + batch_size)
        feats = model.image_features(images[sl].to(device), ids[sl].to(device))  # (b, hidden)
        views = crop_view_rotation(K[sl], images.shape[-1])  # (b, 3, 3)
        scores = torch.empty(feats.shape[0], grid.shape[0], dtype=torch.float64)
        for g0 in range(0, grid.shape[0], chunk):
            queries = (views[:, None] @ grid[None, g0:g0 + chunk]).float().to(device)  # (b, c, 3, 3)
            scores[:, g0:g0 + chunk] = model.scores(feats, queries).double().cpu()
        if not bool(torch.isfinite(scores).all()):
            raise FloatingPointError("IPDF scores are NaN or infinite; the checkpoint's weights are broken")
        out += [RotationDistribution.from_log_density(s, row) for row in scores]
    return out


def evaluate_ipdf(model: IPDF, items: Iterable[Mapping], *, recursion: int = 3,
                  names: Mapping[int, str] | None = None,
                  symmetries: Mapping[int, torch.Tensor] | None = None,
                  levels: Sequence[float] | None = None, seed: int = 0, batch_size: int = 16,
                  progress: bool = True):
    """The paper's protocol for IPDF: meanLL at the true cell, spread, coverage, per object.

    The same numbers as :func:`kipode.evaluate.evaluate_cases` gives Ki-Pode (the same
    :class:`~kipode.evaluate.ObjectResult` scoring), on the crops' IPDF distributions.

    Args:
        model: the network.
        items: crop dicts with ``"image"`` ``(3, r, r)``, ``"obj_id"``, ``"K"`` ``(3, 3)`` and
            ``"R"`` ``(3, 3)`` (e.g. from :func:`kipode.cases.select_items`); grouped by object in
            the order of the ids.
        recursion: level of the grid.
        names: ``{obj_id: name}`` for the per-object keys (default ``obj_<id>``).
        symmetries: ``{obj_id: (S, 3, 3)}`` for the symmetric reading (optional).
        levels: credible levels of the coverage (default 0.5, 0.9, 0.95).
        seed: seed of the tie-breaking draws of the credible mass.
        batch_size: crops per forward pass.
        progress: show a tqdm bar.

    Returns:
        An :class:`~kipode.evaluate.EvaluationResult` with ``method="ipdf"``; its ``seconds`` is
        the time of the network and the normalisation, all of IPDF's inference.
    """
    from tqdm.auto import tqdm

    items = sorted(items, key=lambda it: int(it["obj_id"]))  # stable: the order within an object kept
    if not items:
        raise ValueError("items: empty, nothing to evaluate")
    names, symmetries = dict(names or {}), dict(symmetries or {})
    result = EvaluationResult(recursion=check_recursion(recursion), approx=None, method=METHOD,
                              levels=tuple(levels or DEFAULT_LEVELS))
    gen = torch.Generator().manual_seed(int(seed))
    start = time.perf_counter()
    bar = tqdm(total=len(items), desc=f"IPDF distributions (recursion {recursion})", disable=not progress,
               unit="img", file=sys.stderr)
    for b0 in range(0, len(items), batch_size):
        chunk = items[b0:b0 + batch_size]
        images = torch.stack([as_tensor(it["image"], "image").float() for it in chunk])
        ids = [int(it["obj_id"]) for it in chunk]
        K = torch.stack([as_tensor(it["K"], "K", dtype=torch.float64) for it in chunk])
        dists = predict_distributions(model, images, torch.tensor(ids), K, recursion=recursion,
                                      batch_size=batch_size)
        for it, oid, dist in zip(chunk, ids, dists):
            name = names.get(oid, f"obj_{oid:06d}")
            result.objects.setdefault(name, ObjectResult(name)).score(
                dist, as_tensor(it["R"], "R", dtype=torch.float64), symmetries.get(oid), gen)
        bar.update(len(chunk))
    bar.close()
    result.seconds = time.perf_counter() - start
    return result
