"""Evaluation cases: one test crop each, with a model's or the ideal network's heatmaps.

The evaluation protocol (:mod:`kipode.evaluate`) runs over :class:`EvalCase` objects, one per test
crop: its log-heatmaps, the object's keypoints, the crop's intrinsics, the position estimate and
the true pose. :func:`make_cases` makes them from a crop dataset (``kipode.data.crops.CropDataset``
or dicts), running a ``KeypointUNet`` in batches or drawing the oracle's heatmaps
(:mod:`kipode.oracle`); the network runs once per crop, so several approximations or recursions can
then re-score the same cases.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable, Mapping

import torch
from tqdm.auto import tqdm

from kipode._checks import as_tensor
from kipode.metrics import EvalCase
from kipode.model import predict_log_heatmaps
from kipode.objects import OBJECT_NAMES, make_object, procedural_names
from kipode.oracle import oracle_log_heatmaps, symmetric_oracle_log_heatmaps

__all__ = ["EvalCase", "make_cases", "select_items"]


def _item_value(item, key):
    if isinstance(item, Mapping):
        if key not in item:
            raise KeyError(f"dataset item: missing key {key!r}; has {sorted(item)}")
        return item[key]
    return getattr(item, key)


def select_items(dataset: Iterable, images_per_object: int | None = None) -> tuple[Iterable, int | None]:
    """The items of a crop dataset the protocol scores: the first ``images_per_object`` of each object.

    A crop dataset over BOP records (with ``records`` and ``__getitem__``, like
    ``kipode.data.crops.CropDataset``) is picked by its records' obj_ids first, so only the crops
    kept are cut; any other iterable is filtered as it is read. Every method is scored on the
    items this gives (Ki-Pode's :func:`make_cases`, IPDF's :func:`kipode.baselines.ipdf.evaluate_ipdf`).

    Args:
        dataset: crop items (dicts or objects with ``obj_id``).
        images_per_object: at most this many items of each object (``None``: all).

    Returns:
        ``(items, count)``: an iterable of the kept items in the dataset's order, and their number
        (``None`` when it is not known before reading).
    """
    if images_per_object is not None and (not isinstance(images_per_object, int) or images_per_object < 1):
        raise ValueError(f"images_per_object: must be a positive int, got {images_per_object!r}")
    total = len(dataset) if hasattr(dataset, "__len__") else None
    if images_per_object is None:
        return dataset, total
    records = getattr(dataset, "records", None)
    if records is not None and hasattr(dataset, "__getitem__"):
        seen: dict[int, int] = {}
        picked = []
        for i, rec in enumerate(records):
            oid = int(rec.obj_id)
            if seen.get(oid, 0) < images_per_object:
                seen[oid] = seen.get(oid, 0) + 1
                picked.append(i)
        return (dataset[i] for i in picked), len(picked)

    def filtered():
        counts: dict[int, int] = {}
        for item in dataset:
            oid = int(_item_value(item, "obj_id"))
            if counts.get(oid, 0) < images_per_object:
                counts[oid] = counts.get(oid, 0) + 1
                yield item

    return filtered(), None


def make_cases(
    dataset: Iterable,
    keypoints: Mapping[int, torch.Tensor],
    *,
    model=None,
    images_per_object: int | None = None,
    oracle_sigma: float = 1.0,
    names: Mapping[int, str] | None = None,
    symmetries: Mapping[int, torch.Tensor] | None = None,
    oracle_symmetries: Mapping[int, torch.Tensor | tuple] | None = None,
    batch_size: int = 16,
    progress: bool = True,
) -> list[EvalCase]:
    """Turn crop-dataset items into evaluation cases, with a model's or the oracle's heatmaps.

    Args:
        dataset: an iterable of crop items (``kipode.data.crops.CropDataset`` or dicts with
            ``"image"``, ``"K"``, ``"R"``, ``"t"``, ``"t_est"``, ``"obj_id"``, ``"keypoints_2d"``).
        keypoints: obj_id -> ``(N, 3)`` object-frame keypoints (the model's own for a model).
        model: a ``KeypointUNet``; ``None`` uses :func:`kipode.oracle.oracle_log_heatmaps`
            around the true projected keypoints.
        images_per_object: keep at most this many items per object (the first ones).
        oracle_sigma: width in pixels of the oracle's Gaussians.
        names: obj_id -> name (the procedural objects' names by default, ``obj_<id>`` else).
        symmetries: obj_id -> ``(S, 3, 3)`` (the procedural objects' own by default).
        oracle_symmetries: with ``model=None``, obj_id -> the symmetries ``(S, 3, 3)`` to mix
            the oracle's Gaussians over (:func:`kipode.oracle.symmetric_oracle_log_heatmaps`: a
            perfect network that cannot tell the symmetric poses apart), or a pair
            ``(symmetries, centre)`` when the axes miss the object's origin; objects not listed
            get one Gaussian per keypoint.
        batch_size: crops per forward pass of the model.
        progress: show a tqdm bar.

    Returns:
        A list of :class:`EvalCase`, in the dataset's order.
    """
    names = dict(procedural_names() if names is None else names)
    if symmetries is None:  # the procedural objects' own, for their own ids and names only
        symmetries = {i: make_object(n).symmetries() for i, n in names.items()
                      if n in OBJECT_NAMES and procedural_names().get(i) == n}
    if oracle_symmetries is not None and model is not None:
        raise ValueError("oracle_symmetries: only for the oracle (model=None); "
                         "a model draws its own heatmaps")
    mixtures = {int(oid): (v if isinstance(v, tuple) else (v, None))
                for oid, v in (oracle_symmetries or {}).items()}
    pending: list[dict] = []
    cases: list[EvalCase] = []

    def flush():
        if not pending:
            return
        if model is None:

            heat = [oracle_log_heatmaps(p["keypoints_2d"], p["image"].shape[-1], oracle_sigma)
                    if p["obj_id"] not in mixtures else
                    symmetric_oracle_log_heatmaps(p["keypoints"], p["R"], p["t"], p["K"],
                                                  mixtures[p["obj_id"]][0], p["image"].shape[-1],
                                                  oracle_sigma, centre=mixtures[p["obj_id"]][1])
                    for p in pending]
        else:

            images = torch.stack([p["image"] for p in pending])
            ids = torch.tensor([p["obj_id"] for p in pending])
            heat = list(predict_log_heatmaps(model, images, ids, batch_size=batch_size).cpu())
        for p, h in zip(pending, heat):
            oid = p["obj_id"]
            cases.append(EvalCase(
                name=names.get(oid, f"obj_{oid:06d}"), log_heatmaps=h.to(torch.float32),
                keypoints=p["keypoints"], K=p["K"], t_est=p["t_est"], R=p["R"], t=p["t"],
                symmetries=symmetries.get(oid)))
        pending.clear()

    source, total = select_items(dataset, images_per_object)
    bar = tqdm(source, desc="heatmaps" if model is not None else "oracle heatmaps", total=total,
               disable=not progress, unit="img", file=sys.stderr)
    for item in bar:
        oid = int(_item_value(item, "obj_id"))
        if oid not in keypoints:
            raise ValueError(f"keypoints: no keypoints for obj_id {oid}; have {sorted(keypoints)}")
        pending.append({
            "obj_id": oid,
            "image": as_tensor(_item_value(item, "image"), "image").to(torch.float32),
            "keypoints_2d": as_tensor(_item_value(item, "keypoints_2d"), "keypoints_2d").to(torch.float64),
            "keypoints": as_tensor(keypoints[oid], "keypoints").to(torch.float64),
            "K": as_tensor(_item_value(item, "K"), "K").to(torch.float64),
            "t_est": as_tensor(_item_value(item, "t_est"), "t_est").to(torch.float64),
            "R": as_tensor(_item_value(item, "R"), "R").to(torch.float64),
            "t": as_tensor(_item_value(item, "t"), "t").to(torch.float64),
        })
        if len(pending) >= batch_size:
            flush()
    flush()
    if not cases:
        raise ValueError("dataset: no items to evaluate")
    order = {name: oid for oid, name in sorted(names.items(), reverse=True)}
    return sorted(cases, key=lambda c: order.get(c.name, 1 << 30))  # by obj_id, stable within one
