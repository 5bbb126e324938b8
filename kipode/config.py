"""The settings of a training run: :class:`TrainConfig` (the options of ``python -m kipode train``).

A config is a plain dataclass: everything a run depends on, checked by :meth:`TrainConfig.check`
(a ``ValueError`` naming the first bad option), stored in every checkpoint the run writes.
:func:`quick_config` gives the settings of quick mode (a few steps on a tiny set, for tests).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from kipode.data.crops import check_sigma

__all__ = ["TrainConfig", "quick_config", "PRECISIONS", "METHODS"]

#: The values of ``TrainConfig.precision``.
PRECISIONS = ("auto", "fp32", "bf16", "fp16")
#: The values of ``TrainConfig.method``: Ki-Pode's keypoint U-Net, or the IPDF baseline.
METHODS = ("kipode", "ipdf")


@dataclass
class TrainConfig:
    """Everything a training run depends on (the command line's options).

    Attributes:
        method: ``"kipode"`` (the keypoint U-Net, Eq. 7 loss) or ``"ipdf"`` (the IPDF baseline,
            :mod:`kipode.baselines.ipdf`: the same encoder, data, crops and augmentations).
        dataset: ``"synthetic"`` (kipode's procedural objects, written under ``<out>/synthetic``)
            or the root of a BOP dataset.
        out: output folder (checkpoints, history, loss curve).
        epochs: passes over the training crops.
        batch_size: crops per step: the global batch, over all processes under torchrun (each of
            K processes takes ``batch_size / K``; a multiple of K).
        crop_size: crop side r in pixels, a multiple of 32.
        width: channel multiplier of the U-Net (1.0 = the paper's ResNet-18 U-Net).
        lr: peak learning rate of AdamW.
        weight_decay: AdamW's decoupled weight decay.
        seed: seeds the weights, the batch order, the augmentations and the synthetic data.
        device: ``"cpu"``, ``"cuda"`` or ``"mps"``.
        resume: continue from ``<out>/last.pt`` when it exists.
        quick: the run used quick mode's settings (a handful of steps on a tiny set), as
            :func:`quick_config` makes them; recorded, never applied by ``train`` itself.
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
        workers: DataLoader worker processes reading the crops (0: this process); the items are
            seeded, so the batches are the same for any number.
        augment: the paper's training augmentations.
        cutout: with ``augment``, the probability that a crop gets coarse dropout (a few rectangles
            painted over, :func:`kipode.data.augment.coarse_dropout`): occlusion the renders lack.
        n_keypoints: keypoints per object (paper: 16).
        sigma: standard deviation of the target Gaussians in pixels (paper: 1). Its blur stays in the
            heatmaps and so in the pose distribution. 0: one-hot targets, all the mass on the pixel
            nearest the projected keypoint, clamped into the crop (the paper's unregularised class,
            :func:`kipode.data.crops.one_hot_heatmaps`).
        pretrained: a local torchvision ``resnet18`` state_dict for the encoder (width 1 only).
        init_backbone: a kipode checkpoint whose encoder and decoder the run starts from, whatever
            its objects (the per-object head starts afresh): new objects, e.g. a real dataset's.
        init: a kipode checkpoint (``model.pt``) whose weights the run starts from (fine-tuning,
            e.g. on more data); the optimizer and learning-rate schedule start afresh.
        export: also write the final model (and its curve and history) to this ``.pt`` path.
        half: store the exported model's weights as float16.
        precision: ``"auto"`` (float16 autocast with a gradient scaler on CUDA, float32
            elsewhere), ``"fp16"`` (the same, CUDA only), ``"bf16"`` (bfloat16 autocast, CPU or
            CUDA) or ``"fp32"``.
        train_split: the BOP split of a dataset folder to train on.
        val_split: the BOP split to validate on (missing: the last 5 % of the training images' crops
            are held out).
        cache_gb: keep up to this many GB of decoded training images in memory.
        plot: draw ``loss_curve.png`` (at the end, and at epoch ends at most once a minute).
        progress: show tqdm progress bars (training steps, writing the synthetic data); the log
            lines are printed either way.
        ipdf_hidden: with ``method="ipdf"``: the MLP's units per layer (IPDF's 256).
        ipdf_layers: with ``method="ipdf"``: the MLP's hidden layers.
        ipdf_frequencies: with ``method="ipdf"``: the positional encoding's frequencies.
        ipdf_queries_recursion: with ``method="ipdf"``: HEALPix level of each step's query grid
            (``72 * 8**s`` rotations besides the truth; 2: 4 608).
    """

    method: str = field(default="kipode", metadata={"choices": METHODS})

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
    resume: bool = field(default=False, metadata={"action": "store_true"})
    quick: bool = field(default=False, metadata={"action": "store_true", "help": (
        "a handful of steps on a tiny set, in seconds (also on with KIPODE_QUICK=1 or CI=true)")})
    objects: list[str] | None = field(default=None, metadata={"nargs": "+"})
    images_per_object: int = 400
    val_images_per_object: int = 8
    val_every: int = 500
    val_recursion: int = 2
    checkpoint_minutes: float = 5.0
    log_every: int = 50
    max_steps: int | None = None
    threads: int | None = None
    workers: int = 0
    augment: bool = field(default=True, metadata={"flag": "--no-augment", "action": "store_false",
                                                  "help": "turn the augmentations off"})
    cutout: float = 0.0
    n_keypoints: int = 16
    sigma: float = 1.0
    pretrained: str | None = None
    init: str | None = None
    init_backbone: str | None = None
    export: str | None = None
    half: bool = field(default=False, metadata={"action": "store_true"})
    precision: str = field(default="auto", metadata={"choices": PRECISIONS})
    train_split: str = "train"
    val_split: str = "val"
    cache_gb: float = 4.0
    plot: bool = field(default=True, metadata={"flag": "--no-plot", "action": "store_false",
                                               "help": "draw no loss_curve.png"})
    progress: bool = field(default=True, metadata={"flag": "--no-progress", "action": "store_false",
                                                   "help": "no progress bars"})
    ipdf_hidden: int = 256
    ipdf_layers: int = 4
    ipdf_frequencies: int = 3
    ipdf_queries_recursion: int = 2

    def check(self) -> TrainConfig:
        """Raise a ``ValueError`` naming the first bad option; return self.

        The options of one method (IPDF's ``ipdf_*``) are checked by that method
        (:func:`kipode.methods.check_run_config`), not here."""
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
        if self.method not in METHODS:
            raise ValueError(f"method: must be one of {METHODS}, got {self.method!r}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision: must be one of {PRECISIONS}, got {self.precision!r}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps: must be a positive int or None, got {self.max_steps}")

        check_sigma(self.sigma, zero=True)
        return self


def quick_config(**overrides) -> TrainConfig:
    """The settings of quick mode: two objects, a few tiny crops, a few steps (seconds on a CPU).

    Every keyword given wins over quick mode's value (the command line passes the options the user
    gave); an ``epochs`` given without ``max_steps`` also lifts quick mode's cap of 4 steps, so the
    run trains the epochs asked for.

    Example:
        >>> c = quick_config(out="/tmp/x")
        >>> c.crop_size, c.width, c.max_steps
        (32, 0.25, 4)
        >>> c = quick_config(epochs=2, width=0.5)
        >>> c.epochs, c.max_steps, c.width, c.crop_size
        (2, None, 0.5, 32)
    """
    base = dict(objects=["box", "clamp"], images_per_object=3, val_images_per_object=1, epochs=4,
                batch_size=4, crop_size=32, width=0.25, max_steps=4, val_every=0, val_recursion=0,
                log_every=1, quick=True, n_keypoints=16)
    if "epochs" in overrides and "max_steps" not in overrides:
        base["max_steps"] = None
    base.update(overrides)
    return TrainConfig(**base)
