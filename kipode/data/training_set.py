"""The data of a training run: the crops to train on, the validation crops, keypoints and names.

The scheme: :func:`make_datasets` turns a training configuration (:class:`kipode.config.TrainConfig`)
into

* a training :class:`~kipode.data.crops.CropDataset` over the dataset's training records, whose
  decoded images are shared through a bounded in-memory cache (a JPEG decode costs more than the
  crop itself);
* a small, fixed, balanced list of validation crops: the first ``val_images_per_object`` records
  of each object, without augmentation;
* the objects' keypoints, furthest-point-sampled with seed 0
  (:func:`kipode.keypoints.object_keypoints`), and their names.

``dataset="synthetic"`` writes kipode's procedural objects as a BOP dataset under
``<out>/synthetic`` (resumably), the training images with seed ``seed + TRAIN_SEED_OFFSET`` and
the validation images with ``seed + VAL_SEED_OFFSET``, so evaluation sets made from small seeds
(0, 1, 2, ...) are unseen. Any other value is the root of a BOP dataset, which brings its own
objects (:func:`kipode.data.bop.dataset_objects`: meshes, names, symmetries).

Nothing here imports ``kipode.model`` or above: the configuration is only read.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from kipode.config import TrainConfig
from kipode.data.bop import BopDataset, dataset_objects
from kipode.data.crops import CropDataset
from kipode.data.synthetic import default_render_workers, write_dataset
from kipode.keypoints import object_keypoints
from kipode.objects import OBJECT_NAMES, make_object

__all__ = ["make_datasets", "keypoints_in_front", "TRAIN_SEED_OFFSET", "VAL_SEED_OFFSET"]

#: Added to the run's seed for the synthetic training images.
TRAIN_SEED_OFFSET = 10_000
#: Added to the run's seed for the synthetic validation images (and their crops).
VAL_SEED_OFFSET = 20_000


class _CachedRecord:
    """A record whose decoded ``rgb`` image is shared through a cache (a JPEG decode costs more
    than the crop itself); every other attribute is the wrapped record's."""

    def __init__(self, record, cache: dict, budget: list):
        self._record, self._cache, self._budget = record, cache, budget

    @property
    def rgb(self) -> np.ndarray:
        key = getattr(self._record, "rgb_path", None) or (getattr(self._record, "scene_id", None),
                                                          getattr(self._record, "im_id", id(self._record)))
        img = self._cache.get(key)
        if img is None:
            img = self._record.rgb
            if self._budget[0] >= img.nbytes:
                self._cache[key] = img
                self._budget[0] -= img.nbytes
        return img

    def __getattr__(self, name):
        return getattr(self._record, name)


def _cached(records, max_bytes: float) -> list:
    """Wrap records so their images are decoded once, up to ``max_bytes`` of images in memory."""
    cache: dict = {}
    budget = [float(max_bytes)]  # shared by all the records of one dataset
    return [_CachedRecord(r, cache, budget) for r in records]


def keypoints_in_front(records, keypoints: dict) -> tuple[list, int]:
    """The records whose every keypoint lies in front of the camera (depth > 0), and how many were not.

    A rendered scene can push an object against the lens, so that part of it lies behind the camera:
    the crop protocol (:func:`kipode.data.crops.crop_record`) cannot project it and refuses it.

    Args:
        records: records with ``R`` ``(3, 3)``, ``t`` ``(3,)`` metres and ``obj_id``.
        keypoints: ``{obj_id: (N, 3)}`` metres, object frame.

    Returns:
        ``(kept, n_dropped)``, the kept records in their order.
    """
    kp = {int(i): np.asarray(v, dtype=np.float64) for i, v in keypoints.items()}
    kept = []
    for r in records:
        pts = kp.get(int(r.obj_id))
        if pts is None:  # not one of the run's objects: left to the caller's filter
            kept.append(r)
            continue
        depth = pts @ np.asarray(r.R, dtype=np.float64)[2] + float(np.asarray(r.t, dtype=np.float64)[2])
        if (depth > 0).all():
            kept.append(r)
    return kept, len(records) - len(kept)


def make_datasets(config: TrainConfig, log: Callable[[str], None] = print):
    """The training Dataset, validation items, keypoints and names that ``config`` describes.

    For ``dataset="synthetic"`` the BOP data is written (resumably) under ``<out>/synthetic``
    with seeds ``seed + TRAIN_SEED_OFFSET`` (train) and ``seed + VAL_SEED_OFFSET`` (val).

    Args:
        config: the run's settings (a :class:`kipode.config.TrainConfig`); read are ``dataset``, ``out``,
            ``objects``, ``images_per_object``, ``val_images_per_object``, ``seed``, ``progress``,
            ``train_split``, ``val_split``, ``n_keypoints``, ``cache_gb``, ``crop_size``, ``augment``
            and ``sigma``.
        log: where progress lines go.

    Returns:
        ``(train_set, val_items, keypoints, names)``: a :class:`~kipode.data.crops.CropDataset`, a
        list of crop dicts, ``{obj_id: (n_keypoints, 3) float32 tensor}`` metres (object frame),
        and ``{obj_id: name}``.

    Raises:
        FileNotFoundError: ``config.dataset`` is neither ``"synthetic"`` nor a folder.
        ValueError: the dataset has no usable training records.
    """
    if config.dataset == "synthetic":
        chosen = config.objects or list(OBJECT_NAMES)
        objs = [make_object(n) for n in chosen]
        root = Path(config.out) / "synthetic"
        t0 = time.perf_counter()
        # write_dataset puts 1 to min(3, objects) annotated objects in each image, each at most once.
        per_image = (1, min(3, len(objs)))
        mean_per_image = sum(per_image) / 2
        n_train = max(1, math.ceil(config.images_per_object * len(objs) / mean_per_image))
        write_dataset(root, objs, split="train", n_images=n_train,
                      seed=config.seed + TRAIN_SEED_OFFSET, objects_per_image=per_image,
                      progress=config.progress, workers=default_render_workers())
        if config.val_images_per_object:
            n_val = max(1, math.ceil(config.val_images_per_object * len(objs) / mean_per_image))
            write_dataset(root, objs, split="val", n_images=n_val,
                          seed=config.seed + VAL_SEED_OFFSET, objects_per_image=per_image,
                          progress=config.progress, workers=default_render_workers())
        log(f"synthetic data ready in {root} ({time.perf_counter() - t0:.1f} s)")
        train_records = BopDataset(root, split="train")
        val_records = BopDataset(root, split="val") if config.val_images_per_object else []
        keep = {o.obj_id for o in objs}
        names = {o.obj_id: o.name for o in objs}
    else:
        root = Path(config.dataset)
        if not root.is_dir():
            raise FileNotFoundError(f"dataset: no BOP dataset folder at {root}")
        train_records = BopDataset(root, split=config.train_split)
        if (root / config.val_split).is_dir():
            val_records = BopDataset(root, split=config.val_split)
        else:
            n_hold = max(1, len(train_records) // 20)
            all_records = list(train_records)
            train_records, val_records = all_records[:-n_hold], all_records[-n_hold:]
        keep = None
        names = None
    train_records = [r for r in train_records if keep is None or r.obj_id in keep]
    obj_ids = sorted({int(r.obj_id) for r in train_records})
    if not obj_ids:
        raise ValueError(f"dataset: {root} has no usable training records")
    if names is None:  # the dataset's own objects, never another's with the same ids
        objs = dataset_objects(root, obj_ids=obj_ids)
        names = {o.obj_id: o.name for o in objs}
    else:
        objs = [o for o in objs if o.obj_id in obj_ids]
    keypoints = object_keypoints(objs, n=config.n_keypoints, seed=0)
    train_records, dropped = keypoints_in_front(train_records, keypoints)
    val_records, dropped_val = keypoints_in_front(val_records, keypoints)
    if dropped or dropped_val:
        log(f"{dropped} training and {dropped_val} validation instances left out: some of their keypoints "
            "lie behind the camera (an object pushed against the lens), where no crop can be cut")
    train_set = CropDataset(_cached(train_records, config.cache_gb * 1e9), keypoints,
                            crop_size=config.crop_size, augment=config.augment, seed=config.seed,
                            cutout=config.cutout,
                            sigma=config.sigma)
    val_items = []
    if config.val_images_per_object and len(val_records):
        # A fixed, small, balanced validation set: the first crops of each object, no augmentation.
        per: dict[int, list] = {}
        for r in val_records:
            if int(r.obj_id) in keypoints and len(per.setdefault(int(r.obj_id), [])) < \
                    config.val_images_per_object:
                per[int(r.obj_id)].append(r)
        chosen_records = [r for i in sorted(per) for r in per[i]]
        val_set = CropDataset(chosen_records, keypoints, crop_size=config.crop_size, augment=False,
                              seed=config.seed + VAL_SEED_OFFSET, sigma=config.sigma)
        val_items = [val_set[i] for i in range(len(val_set))]
    return train_set, val_items, keypoints, names
