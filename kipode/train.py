"""Training the keypoint network: the loop, validation with meanLL, checkpoints and resuming.

The scheme:

* Data: a BOP dataset (kipode's synthetic one by default, written on first use and reused)
  read by :class:`kipode.data.bop.BopDataset`, cut into crops with Gaussian target heatmaps by
  :class:`kipode.data.crops.CropDataset` (the paper's crop protocol and augmentations).
  :func:`fit` itself takes any ``Dataset`` whose items are dicts with ``"image"``
  ``(3, r, r)`` in ``[0, 1]``, ``"target"`` ``(N, r, r)`` and ``"obj_id"``; validation items also
  need ``"K"``, ``"R"`` and ``"t_est"``.
* Loss: Eq. 7 (:func:`kipode.model.heatmap_loss`), AdamW, a linear warm-up then a cosine decay
  of the learning rate over all steps.
* Order: epoch ``e`` visits the crops in a permutation drawn from a generator seeded with
  ``(seed, e)``, so a resumed run sees exactly the batches the uninterrupted run would have.
* Validation: every ``val_every`` steps and at each epoch's end, the paper's metric (meanLL of
  the true rotation at its nearest HEALPix cell, :func:`kipode.distribution.rotation_distribution`)
  on a small fixed set of crops, per object and averaged over objects.
* Checkpoints: ``<out>/last.pt`` (weights + optimizer, scheduler, scaler and RNG states, the
  history) every ``checkpoint_minutes`` and at each epoch's end, written atomically;
  ``<out>/model.pt`` (weights and metadata only) at each epoch's end and at the finish.
  ``resume=True`` continues from ``last.pt`` at the same step with the same optimizer state and
  RNG; without a ``last.pt`` it starts afresh.
* Records: ``<out>/history.json`` and ``<out>/loss_curve.png`` (training loss and validation
  meanLL against the step), training and inference images per second.
* Precision (``precision``): ``"auto"`` is float16 autocast with a gradient scaler on CUDA and
  float32 elsewhere; ``"bf16"`` is bfloat16 autocast (no scaler: bfloat16 has float32's range),
  about twice as fast as float32 on CPUs with AMX or AVX512-BF16 units; ``"fp32"`` turns mixed
  precision off. The weights, the optimizer and the log-softmax of the heatmaps stay float32.
  On the CPU the network runs in the channels-last memory layout (oneDNN's fast path).

Synthetic data seeds: the training images use ``seed + 10000`` and the validation images
``seed + 20000``, so evaluation sets made from small seeds (0, 1, 2, ...) are unseen.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import random
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from kipode._env import quick_mode
from kipode.checkpoint import keypoints_from_meta, load_checkpoint, model_metadata, save_checkpoint
from kipode.data.crops import target_entropy
from kipode.model import KeypointUNet, heatmap_loss, load_imagenet_weights, predict_log_heatmaps

__all__ = [
    "TrainConfig",
    "quick_config",
    "fit",
    "train",
    "validate",
    "plot_history",
    "make_datasets",
    "object_keypoints",
    "export_model",
    "init_from_checkpoint",
    "TRAIN_SEED_OFFSET",
    "VAL_SEED_OFFSET",
]

TRAIN_SEED_OFFSET = 10_000
VAL_SEED_OFFSET = 20_000
#: The values of ``TrainConfig.precision``.
PRECISIONS = ("auto", "fp32", "bf16")


@dataclass
class TrainConfig:
    """Everything a training run depends on (the command line's options).

    Attributes:
        dataset: ``"synthetic"`` (kipode's procedural objects, written under ``<out>/synthetic``)
            or the root of a BOP dataset.
        out: output folder (checkpoints, history, loss curve).
        epochs: passes over the training crops.
        batch_size: crops per step.
        crop_size: crop side r in pixels, a multiple of 32.
        width: channel multiplier of the U-Net (1.0 = the paper's ResNet-18 U-Net).
        lr: peak learning rate of AdamW.
        weight_decay: AdamW's decoupled weight decay.
        seed: seeds the weights, the batch order, the augmentations and the synthetic data.
        device: ``"cpu"``, ``"cuda"`` or ``"mps"``.
        resume: continue from ``<out>/last.pt`` when it exists.
        quick: a handful of steps on a tiny set (tests, notebooks); also on under ``quick_mode()``.
        objects: names of the procedural objects for ``dataset="synthetic"`` (default: all).
        images_per_object: synthetic training instances per object (images hold 1 to 3 objects,
            so about ``images_per_object * n_objects / 2`` images are rendered).
        val_images_per_object: validation crops per object.
        val_every: validate every this many steps (0: only at each epoch's end).
        val_recursion: HEALPix recursion of the validation grid.
        checkpoint_minutes: write ``last.pt`` at least this often.
        log_every: print a line every this many steps.
        max_steps: stop after this many steps in all (``None``: run all epochs).
        threads: ``torch.set_num_threads`` (``None``: leave torch's default).
        workers: DataLoader worker processes.
        augment: the paper's training augmentations.
        n_keypoints: keypoints per object (paper: 16).
        sigma: standard deviation of the target Gaussians in pixels (paper: 1). Its blur stays in the
            heatmaps and so in the pose distribution: on 64 px crops 0.25 scored higher
            (data/models/README.md).
        pretrained: a local torchvision ``resnet18`` state_dict for the encoder (width 1 only).
        init: a kipode checkpoint (``model.pt``) whose weights the run starts from (fine-tuning,
            e.g. on more data); the optimizer and learning-rate schedule start afresh.
        export: also write the final model (and its curve and history) to this ``.pt`` path.
        half: store the exported model's weights as float16.
        precision: ``"auto"`` (float16 autocast on CUDA, float32 elsewhere), ``"bf16"`` (bfloat16
            autocast, CPU or CUDA) or ``"fp32"``.
        train_split, val_split: BOP split names of a dataset folder (``val_split`` missing:
            the last 5 % of the training images' crops are held out).
        cache_gb: keep up to this many GB of decoded training images in memory.
        plot: draw ``loss_curve.png`` (at the end, and at epoch ends at most once a minute).
        progress: show tqdm progress bars (training steps, writing the synthetic data); the log
            lines are printed either way.
    """

    dataset: str = "synthetic"
    out: str = "runs/train"
    epochs: int = 10
    batch_size: int = 32
    crop_size: int = 64
    width: float = 0.5
    lr: float = 2e-3
    weight_decay: float = 1e-4
    seed: int = 0
    device: str = "cpu"
    resume: bool = False
    quick: bool = False
    objects: list[str] | None = None
    images_per_object: int = 400
    val_images_per_object: int = 8
    val_every: int = 500
    val_recursion: int = 2
    checkpoint_minutes: float = 5.0
    log_every: int = 50
    max_steps: int | None = None
    threads: int | None = None
    workers: int = 0
    augment: bool = True
    n_keypoints: int = 16
    sigma: float = 1.0
    pretrained: str | None = None
    init: str | None = None
    export: str | None = None
    half: bool = False
    precision: str = "auto"
    train_split: str = "train"
    val_split: str = "val"
    cache_gb: float = 4.0
    plot: bool = True
    progress: bool = True
    extra: dict = field(default_factory=dict)

    def check(self) -> TrainConfig:
        """Raise a ``ValueError`` naming the first bad option; return self."""
        for name in ("epochs", "batch_size", "crop_size", "n_keypoints", "images_per_object", "log_every"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}: must be a positive int, got {v!r}")
        if self.crop_size % 32:
            raise ValueError(f"crop_size: must be a multiple of 32 (the encoder's stride), "
                             f"got {self.crop_size}")
        if not 0 < self.width <= 4:
            raise ValueError(f"width: must be in (0, 4], got {self.width}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"lr: must be positive, got {self.lr}")
        if self.device not in ("cpu", "cuda", "mps") and not self.device.startswith("cuda:"):
            raise ValueError(f"device: must be 'cpu', 'cuda' or 'mps', got {self.device!r}")
        if self.val_every < 0 or self.val_images_per_object < 0 or self.workers < 0:
            raise ValueError("val_every, val_images_per_object and workers must be >= 0")
        if not 0 <= self.val_recursion <= 4:
            raise ValueError(f"val_recursion: must be in 0..4, got {self.val_recursion}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision: must be one of {PRECISIONS}, got {self.precision!r}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps: must be a positive int or None, got {self.max_steps}")
        return self


def quick_config(**overrides) -> TrainConfig:
    """The settings of quick mode: two objects, a few tiny crops, a few steps (seconds on a CPU).

    Example:
        >>> c = quick_config(out="/tmp/x")
        >>> c.crop_size, c.width, c.max_steps
        (32, 0.25, 4)
    """
    base = dict(objects=["box", "clamp"], images_per_object=3, val_images_per_object=1, epochs=4,
                batch_size=4, crop_size=32, width=0.25, max_steps=4, val_every=0, val_recursion=0,
                log_every=1, quick=True, n_keypoints=16)
    base.update(overrides)
    return TrainConfig(**base)


# ----------------------------------------------------------------------------- helpers


class _EpochSampler(Sampler):
    """Indices of one epoch: a seeded permutation, starting at ``start`` (for resuming mid-epoch)."""

    def __init__(self, n: int, seed: int, epoch: int, start: int = 0):
        g = torch.Generator().manual_seed(int(seed) * 1_000_003 + int(epoch))
        self.order = torch.randperm(n, generator=g)[start:].tolist()

    def __iter__(self):
        return iter(self.order)

    def __len__(self) -> int:
        return len(self.order)


def _lr_factor(step: int, total: int, warmup: int) -> float:
    """Linear warm-up to 1, then cosine decay to 0.02 at ``total``."""
    if step < warmup:
        return (step + 1) / warmup
    p = min(1.0, (step - warmup) / max(1, total - warmup))
    return 0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * p))


def _rng_state() -> dict:
    np_state = np.random.get_state()  # noqa: NPY002 - the legacy global RNG, saved for resuming
    return {"torch": torch.get_rng_state(), "python": list(random.getstate()[1]),
            "python_version": random.getstate()[0], "python_gauss": random.getstate()[2],
            "numpy": torch.from_numpy(np.asarray(np_state[1]).astype(np.int64)),
            "numpy_pos": int(np_state[2]), "numpy_has_gauss": int(np_state[3]),
            "numpy_gauss": float(np_state[4])}


def _set_rng_state(s: dict) -> None:
    torch.set_rng_state(s["torch"])
    random.setstate((s["python_version"], tuple(s["python"]), s["python_gauss"]))
    np_state = ("MT19937", s["numpy"].numpy().astype(np.uint32), s["numpy_pos"], s["numpy_has_gauss"],
                s["numpy_gauss"])
    np.random.set_state(np_state)  # noqa: NPY002 - the legacy global RNG, restored for resuming


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 - code that still uses the global RNG
    torch.manual_seed(seed)


def _collate(items: list[dict]) -> dict:
    out = {}
    for k in items[0]:
        vals = [it[k] for it in items]
        if isinstance(vals[0], torch.Tensor):
            out[k] = torch.stack(vals)
        elif isinstance(vals[0], np.ndarray):
            out[k] = torch.from_numpy(np.stack(vals))
        elif isinstance(vals[0], (int, float, np.integer, np.floating)):
            out[k] = torch.tensor(vals)
        else:
            out[k] = vals
    return out


def _resolve_device(name: str) -> torch.device:
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device: {name!r} asked for, but torch.cuda.is_available() is False")
    if name == "mps" and not (hasattr(torch.backends, "mps") and torch.backends.mps.is_available()):
        raise ValueError("device: 'mps' asked for, but torch.backends.mps.is_available() is False")
    return torch.device(name)


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


# ----------------------------------------------------------------------------- other runs' checkpoints


def _last_checkpoint(config: TrainConfig) -> Path:
    """``<out>/last.pt``: the resume state :func:`fit` writes and ``resume=True`` continues from."""
    return Path(config.out) / "last.pt"


def _check_same_network(meta: dict, path: Path, model: KeypointUNet, crop_size: int) -> None:
    """Raise a ``ValueError`` naming ``path`` unless its checkpoint has ``model``'s architecture,
    objects and crop size."""
    for key, want in (("crop_size", crop_size), ("width", model.width), ("n_keypoints", model.n_keypoints)):
        if meta[key] != want:
            raise ValueError(f"{path}: was trained with {key}={meta[key]}, this run has {want}")
    ids = [o["obj_id"] for o in meta["objects"]]
    if ids != list(model.obj_ids):
        raise ValueError(f"{path}: serves objects {ids}, this run {list(model.obj_ids)}")


def init_from_checkpoint(model: KeypointUNet, path: str | Path, *, crop_size: int, keypoints: dict) -> dict:
    """Load a trained model's weights into ``model`` to fine-tune it (``TrainConfig.init``).

    The checkpoint must match the run: the same width, keypoint count, crop size, objects and
    object-frame keypoints (heatmap channel ``i`` means keypoint ``i``). Optimizer and schedule are
    not taken from it: a fine-tuning run has its own.

    Returns:
        The checkpoint's metadata.
    """
    path = Path(path)
    ckpt = load_checkpoint(path, map_location="cpu")
    meta = ckpt["meta"]
    _check_same_network(meta, path, model, crop_size)
    theirs = keypoints_from_meta(meta)
    for i, kp in keypoints.items():
        if not torch.allclose(theirs[int(i)], torch.as_tensor(kp, dtype=torch.float32), atol=1e-6):
            raise ValueError(f"{path}: object {i}'s keypoints differ from this run's")
    model.load_state_dict(ckpt["state_dict"])
    return meta


# ----------------------------------------------------------------------------- validation


def validate(model: KeypointUNet, items: Sequence[dict], keypoints: dict, *, recursion: int = 2,
             names: dict | None = None) -> dict:
    """The paper's metric on a few crops: meanLL per object and averaged over objects.

    Args:
        model: the network.
        items: crop dicts with ``"image"``, ``"obj_id"``, ``"K"``, ``"R"``, ``"t_est"``.
        keypoints: ``{obj_id: (N, 3)}`` metres.
        recursion: HEALPix recursion of the rotation grid (paper: 3).
        names: optional ``{obj_id: name}`` for the per-object keys.

    Returns:
        ``{"mean_ll": float, "objects": {name: float}, "n": int, "seconds": float,
        "infer_images_per_s": float}``; ``mean_ll`` is NaN-free (an empty set raises).

    Raises:
        ImportError: with a clear message while ``kipode.distribution`` does not exist yet.
    """
    try:
        from kipode.distribution import rotation_distribution
    except ImportError as err:
        raise ImportError("validation needs kipode.distribution.rotation_distribution (the engine), "
                          f"which could not be imported: {err}") from err
    if len(items) == 0:
        raise ValueError("items: the validation set is empty")
    names = names or {}
    t0 = time.perf_counter()
    images = torch.stack([torch.as_tensor(it["image"]) for it in items])
    ids = torch.tensor([int(it["obj_id"]) for it in items])
    log_h = predict_log_heatmaps(model, images, ids).cpu()  # (B, N, r, r)
    t_infer = time.perf_counter() - t0
    per: dict[str, list[float]] = {}
    for it, lh, i in zip(items, log_h, ids.tolist()):
        dist = rotation_distribution(lh, keypoints[i], torch.as_tensor(it["K"]), torch.as_tensor(it["t_est"]),
                                     recursion=recursion)
        ll = float(dist.log_likelihood(torch.as_tensor(it["R"])))
        per.setdefault(str(names.get(i, i)), []).append(ll)
    objects = {k: float(np.mean(v)) for k, v in per.items()}
    return {"mean_ll": float(np.mean(list(objects.values()))), "objects": objects, "n": len(items),
            "seconds": time.perf_counter() - t0, "infer_images_per_s": len(items) / max(t_infer, 1e-9)}


# ----------------------------------------------------------------------------- plotting


def plot_history(history: dict, path: str | Path, *, title: str = "kipode U-Net training") -> Path:
    """Draw the training loss (raw and smoothed) and the validation meanLL against the step as a PNG.

    Args:
        history: ``{"train": [{"step", "loss", ...}], "val": [{"step", "mean_ll", ...}]}``.
        path: the PNG to write.

    Returns:
        ``path``.
    """
    # A bare Figure draws with its own Agg canvas: no pyplot, so the backend of a notebook
    # (inline) or GUI session is left alone and no figure lingers in pyplot's registry.
    from matplotlib.figure import Figure

    path = Path(path)
    fig = Figure(figsize=(10, 3.6), dpi=90)
    ax = fig.subplots(1, 2)
    tr = history.get("train", [])
    if tr:
        s = np.array([r["step"] for r in tr])
        loss = np.array([r["loss"] for r in tr])
        ax[0].plot(s, loss, color="0.7", lw=0.8, label="loss (per log interval)")
        k = max(1, len(loss) // 20)
        if len(loss) > k:
            smooth = np.convolve(loss, np.ones(k) / k, mode="valid")
            ax[0].plot(s[k - 1:], smooth, color="C0", lw=1.5, label=f"moving mean ({k})")
        floor = history.get("entropy_floor")
        if floor:
            ax[0].axhline(floor, color="k", ls=":", lw=1, label=f"target entropy {floor:.1f}")
        ax[0].legend(fontsize=8)
    ax[0].set_xlabel("step")
    ax[0].set_ylabel("loss, Eq. 7 (nats)")
    ax[0].set_title("training loss")
    va = history.get("val", [])
    if va:
        s = [r["step"] for r in va]
        # Markers on every curve: a short run validates once, and a line through one point draws nothing.
        ax[1].plot(s, [r["mean_ll"] for r in va], "o-", color="k", label="all objects")
        for name in va[-1].get("objects", {}):
            ax[1].plot(s, [r["objects"].get(name, np.nan) for r in va], ".-", lw=0.8, alpha=0.7, label=name)
        ax[1].axhline(-math.log(math.pi**2), color="k", ls=":", lw=1, label="uniform -2.29")
        ax[1].legend(fontsize=7, ncol=2)
    ax[1].set_xlabel("step")
    ax[1].set_ylabel("meanLL")
    ax[1].set_title(f"validation meanLL (recursion {history.get('val_recursion', '?')})")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    tmp = path.with_name(f".{path.stem}.tmp.png")
    fig.savefig(tmp)
    os.replace(tmp, path)
    return path


# ----------------------------------------------------------------------------- the loop


def fit(model: KeypointUNet, train_set: Dataset, config: TrainConfig, *, keypoints: dict,
        val_items: Sequence[dict] | None = None, names: dict | None = None,
        log: Callable[[str], None] | None = None) -> dict:
    """Train ``model`` on ``train_set`` as ``config`` says, with validation, checkpoints and resuming.

    Args:
        model: the network (its ``obj_ids`` cover the dataset's objects).
        train_set: a Dataset of crop dicts (``"image"``, ``"target"``, ``"obj_id"``).
        config: the run's settings; ``config.out`` receives ``last.pt``, ``model.pt``,
            ``history.json`` and ``loss_curve.png``.
        keypoints: ``{obj_id: (N, 3)}`` metres, stored in the checkpoints and used by validation.
        val_items: a few crop dicts for meanLL validation (``None`` or empty: no validation).
        names: optional ``{obj_id: name}``.
        log: where progress lines go (default: ``tqdm.write`` to stderr).

    Returns:
        The history dict: ``train`` and ``val`` records, ``step``, ``epoch``,
        ``train_images_per_s``, ``infer_images_per_s``, ``seconds``.
    """
    from tqdm.auto import tqdm

    config.check()
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    log = log or (lambda s: tqdm.write(s, file=sys.stderr))
    device = _resolve_device(config.device)
    use_amp = device.type == "cuda" and config.precision == "auto"  # float16 needs the gradient scaler
    autocast_dtype = torch.bfloat16 if config.precision == "bf16" else torch.float16
    use_autocast = use_amp or config.precision == "bf16"
    # NHWC is oneDNN's native layout for convolutions: ~20 % faster training on the CPU, same maths.
    memory_format = torch.channels_last if device.type == "cpu" else torch.contiguous_format
    model.to(device, memory_format=memory_format)
    n_items = len(train_set)
    steps_per_epoch = n_items // config.batch_size
    if steps_per_epoch < 1:
        raise ValueError(f"batch_size: {config.batch_size} is larger than the training set ({n_items} crops)")
    total_steps = steps_per_epoch * config.epochs
    if config.max_steps is not None:
        total_steps = min(total_steps, config.max_steps)
    warmup = max(1, min(200, total_steps // 20))
    opt = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: _lr_factor(s, total_steps, warmup))
    scaler = torch.amp.GradScaler("cuda", enabled=use_amp)
    names = names or {}
    sigma = float(config.sigma)
    history = {"train": [], "val": [], "val_recursion": config.val_recursion,
               # Entropy of the discretised 2-D Gaussian targets, summed over the keypoints.
               "entropy_floor": target_entropy(sigma, model.n_keypoints),
               "train_images_per_s": None, "infer_images_per_s": None, "seconds": 0.0}
    step = epoch = step_in_epoch = 0
    last_path = _last_checkpoint(config)
    args_json = json.loads(json.dumps(dataclasses.asdict(config), default=str))

    if config.resume and last_path.is_file():
        ckpt = load_checkpoint(last_path, map_location="cpu")
        meta, tr = ckpt["meta"], ckpt["training"]
        if tr is None:
            raise ValueError(f"{last_path}: holds no training state (optimizer, step) to resume from")
        _check_same_network(meta, last_path, model, config.crop_size)
        if tr.get("total_steps") != total_steps:
            log(f"warning: the run had {tr.get('total_steps')} steps in all, now {total_steps}: "
                "the learning-rate schedule changes")
        model.load_state_dict(ckpt["state_dict"])
        model.to(device)
        opt.load_state_dict(tr["optimizer"])
        sched.load_state_dict(tr["scheduler"])
        if tr.get("scaler") and use_amp:
            scaler.load_state_dict(tr["scaler"])
        _set_rng_state(tr["rng"])
        step, epoch, step_in_epoch = int(tr["step"]), int(tr["epoch"]), int(tr["step_in_epoch"])
        history = meta.get("history", history)
        log(f"resumed from {last_path} at step {step} (epoch {epoch}, step {step_in_epoch} of "
            f"{steps_per_epoch})")
    elif config.resume:
        log(f"--resume: no checkpoint at {last_path} yet, starting afresh")

    def meta_now(**extra):
        return model_metadata(model, keypoints, crop_size=config.crop_size, names=names, sigma=sigma,
                              step=step, epoch=epoch, step_in_epoch=step_in_epoch, history=history,
                              args=args_json, **extra)

    def write_last():
        training = {"optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                    "scaler": scaler.state_dict() if use_amp else None, "rng": _rng_state(),
                    "step": step, "epoch": epoch, "step_in_epoch": step_in_epoch, "total_steps": total_steps}
        save_checkpoint(last_path, model, meta_now(), training=training)
        _atomic_write_text(out / "history.json", json.dumps(history, indent=1))

    last_plot = [time.monotonic()]

    def write_model(final: bool = False):
        save_checkpoint(out / "model.pt", model, meta_now(final=final))
        if config.plot and (final or time.monotonic() - last_plot[0] > 60):  # drawing takes seconds
            plot_history(history, out / "loss_curve.png")
            last_plot[0] = time.monotonic()

    def run_validation():
        if not val_items:
            return
        try:
            res = validate(model, val_items, keypoints, recursion=config.val_recursion, names=names)
        except ImportError as err:
            log(f"validation skipped: {err}")
            return
        except Exception as err:  # noqa: BLE001 - a failing metric must not end a long training run
            log(f"validation failed at step {step} ({type(err).__name__}: {err}); training goes on")
            return
        history["val"].append({"step": step, "epoch": epoch + step_in_epoch / steps_per_epoch,
                               "mean_ll": res["mean_ll"], "objects": res["objects"]})
        history["infer_images_per_s"] = res["infer_images_per_s"]
        per = "  ".join(f"{k} {v:+.2f}" for k, v in res["objects"].items())
        log(f"[val] step {step}: meanLL {res['mean_ll']:+.3f} (recursion {config.val_recursion}, "
            f"{res['n']} crops, {res['seconds']:.1f} s)  {per}")

    if step >= total_steps:
        log(f"nothing to do: the run is complete at step {step} of {total_steps}")
        history["step"], history["epoch"] = step, epoch + step_in_epoch / steps_per_epoch
        write_model(final=True)
        return history

    model.train()
    last_ckpt_time = time.monotonic()
    run_start = time.monotonic()
    seconds_before = float(history.get("seconds", 0.0))
    imgs_timed, time_timed = 0, 0.0
    bar = tqdm(total=total_steps, initial=step, desc="train", unit="step", dynamic_ncols=True,
               mininterval=1.0 if sys.stderr.isatty() else 60.0, file=sys.stderr,
               disable=not config.progress)
    running, running_n = 0.0, 0
    try:
        while step < total_steps:
            if hasattr(train_set, "set_epoch"):
                train_set.set_epoch(epoch)
            sampler = _EpochSampler(n_items, config.seed, epoch, start=step_in_epoch * config.batch_size)
            loader = DataLoader(train_set, batch_size=config.batch_size, sampler=sampler, drop_last=True,
                                num_workers=config.workers, collate_fn=_collate,
                                persistent_workers=False)
            t_batch = time.perf_counter()
            for batch in loader:
                images = batch["image"].to(device, non_blocking=True).float()
                images = images.contiguous(memory_format=memory_format)
                target = batch["target"].to(device, non_blocking=True).float()
                obj_ids = batch["obj_id"].to(device)
                with torch.autocast(device_type=device.type, dtype=autocast_dtype, enabled=use_autocast):
                    log_h = model(images, obj_ids)
                loss = heatmap_loss(log_h, target)
                if not torch.isfinite(loss):
                    raise FloatingPointError(f"loss became {float(loss)} at step {step}; lower --lr")
                opt.zero_grad(set_to_none=True)
                scaler.scale(loss).backward()
                scaler.step(opt)
                scaler.update()
                sched.step()
                step += 1
                step_in_epoch += 1
                now = time.perf_counter()
                imgs_timed += images.shape[0]
                time_timed += now - t_batch
                running += float(loss.detach())
                running_n += 1
                bar.update(1)
                if step % config.log_every == 0 or step == total_steps:
                    ips = imgs_timed / max(time_timed, 1e-9)
                    history["train"].append({"step": step, "epoch": epoch + step_in_epoch / steps_per_epoch,
                                             "loss": running / running_n, "lr": sched.get_last_lr()[0],
                                             "images_per_s": ips})
                    history["train_images_per_s"] = ips
                    bar.set_postfix(loss=f"{running / running_n:.2f}", img_s=f"{ips:.1f}")
                    log(f"step {step}/{total_steps} epoch {epoch + step_in_epoch / steps_per_epoch:.2f} "
                        f"loss {running / running_n:.3f} lr {sched.get_last_lr()[0]:.2e} {ips:.1f} img/s")
                    running, running_n = 0.0, 0
                epoch_done = step_in_epoch >= steps_per_epoch
                if epoch_done:
                    epoch += 1
                    step_in_epoch = 0
                history["seconds"] = seconds_before + time.monotonic() - run_start
                if (config.val_every and step % config.val_every == 0) or epoch_done or step == total_steps:
                    run_validation()
                    model.train()
                if step >= total_steps:
                    break  # the final checkpoints are written below
                if epoch_done or time.monotonic() - last_ckpt_time > 60 * config.checkpoint_minutes:
                    write_last()
                    last_ckpt_time = time.monotonic()
                    if epoch_done:
                        write_model()
                t_batch = time.perf_counter()
    finally:
        bar.close()
    history["seconds"] = seconds_before + time.monotonic() - run_start
    history["step"], history["epoch"] = step, epoch + step_in_epoch / steps_per_epoch
    write_last()
    write_model(final=True)
    log(f"done: {step} steps in {history['seconds'] / 60:.1f} min; {history['train_images_per_s']:.1f} "
        f"training img/s; checkpoints in {out}")
    return history


# ----------------------------------------------------------------------------- data


def object_keypoints(objects, n: int = 16) -> dict[int, torch.Tensor]:
    """Furthest-point-sampled keypoints (seed 0) of procedural objects: ``{obj_id: (n, 3)}`` metres."""
    from kipode.keypoints import farthest_point_sampling

    return {o.obj_id: torch.as_tensor(farthest_point_sampling(o.mesh, n=n, seed=0), dtype=torch.float32)
            for o in objects}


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
    budget = [float(max_bytes)]
    return [_CachedRecord(r, cache, budget) for r in records]


class _MeshObject(NamedTuple):
    obj_id: int
    name: str
    mesh: object


def _dataset_objects(root: Path, obj_ids: Sequence[int]) -> tuple[dict[int, str], list]:
    """Names and meshes of a BOP dataset's objects: kipode's procedural ones when ids and sizes match,
    else the dataset's own ``models/obj_XXXXXX.ply``."""
    from kipode.objects import OBJECT_NAMES, load_mesh, make_object

    info_path = root / "models" / "models_info.json"
    info = json.loads(info_path.read_text()) if info_path.is_file() else {}
    names, objs = {}, []
    for i in obj_ids:
        proc = make_object(OBJECT_NAMES[i - 1]) if 1 <= i <= len(OBJECT_NAMES) else None
        diam = info.get(str(i), {}).get("diameter")
        if proc is not None and (diam is None or abs(diam - proc.models_info["diameter"]) < 0.01 * diam):
            names[i] = proc.name
            objs.append(proc)
            continue
        mesh_path = root / "models" / f"obj_{i:06d}.ply"
        mesh = load_mesh(mesh_path)
        names[i] = f"obj_{i:06d}"
        objs.append(_MeshObject(i, names[i], mesh))
    return names, objs


def make_datasets(config: TrainConfig, log: Callable[[str], None] = print):
    """The training Dataset, validation items, keypoints and names that ``config`` describes.

    For ``dataset="synthetic"`` the BOP data is written (resumably) under ``<out>/synthetic``
    with seeds ``seed + TRAIN_SEED_OFFSET`` (train) and ``seed + VAL_SEED_OFFSET`` (val).

    Returns:
        ``(train_set, val_items, keypoints, names)``.
    """
    from kipode.data.bop import BopDataset
    from kipode.data.crops import CropDataset

    if config.dataset == "synthetic":
        from kipode.data.synthetic import default_render_workers, write_dataset
        from kipode.objects import OBJECT_NAMES, make_object

        chosen = config.objects or list(OBJECT_NAMES)
        objs = [make_object(n) for n in chosen]
        root = Path(config.out) / "synthetic"
        t0 = time.perf_counter()
        # write_dataset puts 1 to min(3, objects) annotated objects in each image, each at most once.
        per_image = (1, min(3, len(objs)))
        mean_per_image = sum(per_image) / 2

        def n_images(per_object: int) -> int:
            return max(1, math.ceil(per_object * len(objs) / mean_per_image))

        write_dataset(root, objs, split="train", n_images=n_images(config.images_per_object),
                      seed=config.seed + TRAIN_SEED_OFFSET, objects_per_image=per_image,
                      progress=config.progress, workers=default_render_workers())
        if config.val_images_per_object:
            write_dataset(root, objs, split="val", n_images=n_images(config.val_images_per_object),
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
    if names is None:
        names, objs = _dataset_objects(root, obj_ids)
    else:
        objs = [o for o in objs if o.obj_id in obj_ids]
    keypoints = object_keypoints(objs, n=config.n_keypoints)
    train_set = CropDataset(_cached(train_records, config.cache_gb * 1e9), keypoints,
                            crop_size=config.crop_size, augment=config.augment, seed=config.seed,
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


def train(config: TrainConfig, log: Callable[[str], None] | None = None) -> dict:
    """Make the datasets and the network ``config`` describes and train it (``python -m kipode train``).

    Returns:
        The history dict of :func:`fit`, plus ``"out"`` (the output folder) and ``"export"``.
    """
    from tqdm.auto import tqdm

    config.check()
    if config.quick or quick_mode():
        config = dataclasses.replace(quick_config(), **{k: getattr(config, k) for k in
                                                        ("out", "seed", "device", "resume", "dataset",
                                                         "plot", "progress", "init")})
    log = log or (lambda s: tqdm.write(s, file=sys.stderr))
    if config.threads:
        torch.set_num_threads(config.threads)
    _seed_everything(config.seed)
    t0 = time.perf_counter()
    train_set, val_items, keypoints, names = make_datasets(config, log=log)
    log(f"{len(train_set)} training crops, {len(val_items)} validation crops, objects "
        f"{[names[i] for i in sorted(keypoints)]} ({time.perf_counter() - t0:.1f} s)")
    _seed_everything(config.seed)
    model = KeypointUNet(sorted(keypoints), config.n_keypoints, width=config.width)
    if config.pretrained:
        load_imagenet_weights(model, config.pretrained)
    if config.init:
        if config.resume and _last_checkpoint(config).is_file():
            log(f"init: {config.init} is not used, the run resumes from {_last_checkpoint(config)}")
        else:
            init_meta = init_from_checkpoint(model, config.init, crop_size=config.crop_size,
                                             keypoints=keypoints)
            log(f"init: weights from {config.init} (trained {init_meta.get('step', '?')} steps)")
    history = fit(model, train_set, config, keypoints=keypoints, val_items=val_items, names=names, log=log)
    result = dict(history, out=str(config.out), export=None)
    if config.export:
        result["export"] = str(export_model(Path(config.out) / "model.pt", config.export, half=config.half))
        log(f"exported the model to {config.export}")
    return result


def export_model(src: str | Path, dst: str | Path, *, half: bool = False) -> Path:
    """Copy a trained ``model.pt`` to ``dst`` (optionally float16), with ``<stem>_loss_curve.png`` and
    ``<stem>_history.json`` beside it.

    The history's ``entropy_floor`` is recomputed from the metadata's ``sigma`` with
    :func:`~kipode.data.crops.target_entropy`, so that runs whose record holds the continuous
    ``N log(2 pi e sigma^2)`` (what ``fit`` wrote until December 2026: far too low for targets narrower
    than half a pixel) are shipped with the exact floor.
    """
    from kipode.checkpoint import load_model

    dst = Path(dst)
    model, meta = load_model(src)
    history = dict(meta.get("history", {}))
    if "sigma" in meta and "entropy_floor" in history:
        history["entropy_floor"] = target_entropy(float(meta["sigma"]), model.n_keypoints)
        meta = dict(meta, history=history)
    save_checkpoint(dst, model, meta, half=half)
    plot_history(history, dst.with_name(f"{dst.stem}_loss_curve.png"))
    _atomic_write_text(dst.with_name(f"{dst.stem}_history.json"), json.dumps(history, indent=1))
    return dst
