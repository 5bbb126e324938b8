"""Pose-estimation methods as values: Ki-Pode and IPDF behind one protocol.

Training, validation, evaluation and the command line hold a :class:`PoseMethod` and call it; none
of them asks for a method by name. A method wraps its network and knows its own loss (Ki-Pode's
heatmap cross-entropy, Eq. 7; IPDF's query loss), how to score crops with the paper's protocol
(Ki-Pode through its keypoint likelihood and an approximation, IPDF through its own density), the
floor of its loss, and what its checkpoints record. The one table from a method's name to its class
is :data:`METHODS` here (and, for the networks alone, :data:`kipode.checkpoint.NETWORKS`).

* :func:`load_method` reads a checkpoint into a method, with its :class:`ModelCard` (what the model
  is: method, objects, keypoints, crop size, width, training budget and data), read once.
* :func:`method_for` wraps a network (a run's, or one a notebook built).
* :func:`new_method` builds the untrained method a :class:`~kipode.config.TrainConfig` describes.

Example:
    >>> from kipode.model import KeypointUNet
    >>> m = method_for(KeypointUNet([1, 2], n_keypoints=4, width=0.25), keypoints={})
    >>> m.name, m.uses_approximations, round(m.loss_floor(1.0), 3) > 0
    ('kipode', True, True)
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Protocol

import torch

from kipode.baselines import ipdf
from kipode.checkpoint import keypoints_from_meta, load_model, names_from_meta
from kipode.config import TrainConfig
from kipode.data.crops import target_entropy
from kipode.evaluate import EvalCase, EvaluationResult, evaluate_cases
from kipode.model import KeypointUNet, heatmap_loss, heatmap_loss_from_logits, predict_log_heatmaps

__all__ = [
    "ModelCard",
    "PoseMethod",
    "KiPodeMethod",
    "IPDFMethod",
    "METHODS",
    "method_for",
    "method_for_run",
    "new_method",
    "check_run_config",
    "load_method",
]


@dataclass(frozen=True)
class ModelCard:
    """What a trained model is, read once from its checkpoint's metadata.

    Attributes:
        method: ``"kipode"`` or ``"ipdf"``.
        objects: ``{obj_id: name}`` of the objects it serves.
        crop_size: the crop side ``r`` in pixels it was trained on.
        width: the network's channel multiplier.
        n_keypoints: ``N`` for Ki-Pode, ``None`` for IPDF.
        budget: the whole training budget, when the checkpoint records one (``meta["budget"]``:
            steps, crops seen, distinct images, seconds), else ``None``.
        dataset: the training data as the run recorded it (``meta["args"]["dataset"]``), or ``None``.
        steps: the training steps of its last run (``meta["step"]``), or ``None``.
    """

    method: str
    objects: dict[int, str]
    crop_size: int
    width: float
    n_keypoints: int | None = None
    budget: dict | None = None
    dataset: str | None = None
    steps: int | None = None

    @classmethod
    def from_metadata(cls, meta: Mapping) -> ModelCard:
        """The card of a checkpoint's metadata (:func:`kipode.checkpoint.model_metadata`)."""
        args = meta.get("args") or {}
        return cls(method=str(meta.get("method", KeypointUNet.method)), objects=names_from_meta(meta),
                   crop_size=int(meta["crop_size"]), width=float(meta["width"]),
                   n_keypoints=int(meta["n_keypoints"]) if "n_keypoints" in meta else None,
                   budget=dict(meta["budget"]) if isinstance(meta.get("budget"), Mapping) else None,
                   dataset=str(args["dataset"]) if isinstance(args, Mapping) and "dataset" in args else None,
                   steps=int(meta["step"]) if "step" in meta else None)


class PoseMethod(Protocol):
    """What every method provides (Ki-Pode: :class:`KiPodeMethod`, IPDF: :class:`IPDFMethod`).

    Attributes:
        name: the method's name, as checkpoints and JSON record it.
        network: its ``torch.nn.Module``.
        card: what the trained model is (:class:`ModelCard`), for a method read from a checkpoint.
        meta: that checkpoint's metadata (``{}`` otherwise).
        uses_approximations: whether its density comes from a keypoint likelihood that the
            approximations of :mod:`kipode.approximations` shape (Ki-Pode), or is the network's own.
        clock_key: the reference clock's name for its training step (:mod:`kipode.ledger`): what a
            step costs depends on the method and on its options (IPDF's number of queries).
    """

    name: str
    network: torch.nn.Module
    card: ModelCard | None
    meta: dict
    uses_approximations: bool
    clock_key: str

    def loss(self, images: torch.Tensor, batch: Mapping, *, net: torch.nn.Module | None = None,
             autocast_dtype: torch.dtype | None = None) -> torch.Tensor:
        """The training loss of one batch, a scalar in nats.

        Args:
            images: ``(B, 3, r, r)`` on the network's device.
            batch: the collated crops (what the method's loss reads of them).
            net: the module to run when it is not :attr:`network` itself (a DDP wrapper).
            autocast_dtype: run the network under ``torch.autocast`` in this dtype (``None``: float32).
        """

    def loss_floor(self, sigma: float) -> float | None:
        """The least value of the loss (Ki-Pode: the targets' entropy), or ``None`` without one."""

    @classmethod
    def check_config(cls, config: TrainConfig) -> None:
        """Raise a ``ValueError`` naming the first bad option of a run that is the method's own."""

    def evaluate(self, items: Sequence[Mapping], *, recursion: int, names: Mapping[int, str] | None = None,
                 symmetries: Mapping[int, torch.Tensor] | None = None, seed: int = 0, progress: bool = False
                 ) -> tuple[EvaluationResult, float]:
        """The paper's protocol on crop dicts (``"image"``, ``"obj_id"``, ``"K"``, ``"R"``, ``"t_est"``):
        the result and the seconds the network took. ``symmetries``: ``{obj_id: (S, 3, 3)}`` for the
        symmetric masses; ``seed``: the credible masses' tie-breaking draws."""


def _autocast(images: torch.Tensor, dtype: torch.dtype | None):
    """``torch.autocast`` in ``dtype`` on the images' device, or a no-op context for ``None``."""
    return torch.autocast(device_type=images.device.type, dtype=dtype or torch.float16,
                          enabled=dtype is not None)


def _was_training(network: torch.nn.Module):
    class _Keep:
        def __enter__(self):
            self.mode = network.training

        def __exit__(self, *exc):
            network.train(self.mode)

    return _Keep()


@dataclass
class KiPodeMethod:
    """Ki-Pode: keypoint heatmaps (Eq. 7 in training) and the keypoint likelihood (Eq. 4-6).

    Args:
        network: the :class:`~kipode.model.KeypointUNet`.
        keypoints: ``{obj_id: (N, 3)}`` metres, every object's keypoints (the likelihood's).
    """

    network: KeypointUNet
    keypoints: dict = field(default_factory=dict)
    card: ModelCard | None = None
    meta: dict = field(default_factory=dict, repr=False)
    name: ClassVar[str] = KeypointUNet.method
    uses_approximations: ClassVar[bool] = True
    clock_key: ClassVar[str] = KeypointUNet.method  # one U-Net step, whatever the run's options

    @classmethod
    def from_metadata(cls, network: KeypointUNet, meta: Mapping) -> KiPodeMethod:
        return cls(network, keypoints_from_meta(meta), ModelCard.from_metadata(meta), dict(meta))

    @classmethod
    def check_config(cls, config: TrainConfig) -> None:
        """Ki-Pode's options are TrainConfig's own (:meth:`TrainConfig.check`): nothing more to check."""

    @classmethod
    def from_config(cls, network: KeypointUNet, config: TrainConfig, keypoints: dict) -> KiPodeMethod:
        return cls(network, keypoints)

    @classmethod
    def new(cls, obj_ids: Sequence[int], config: TrainConfig, keypoints: dict) -> KiPodeMethod:
        return cls(KeypointUNet(sorted(obj_ids), config.n_keypoints, width=config.width), keypoints)

    def loss(self, images: torch.Tensor, batch: Mapping, *, net: torch.nn.Module | None = None,
             autocast_dtype: torch.dtype | None = None) -> torch.Tensor:
        """Eq. 7 of the batch (``batch["obj_id"]``, ``batch["target"]`` ``(B, N, r, r)``). In one
        process from the head's scores (no log-heatmap tensor kept for the backward pass); through
        a wrapper (``net``: DDP syncs gradients only through its forward) from its log-heatmaps.
        The network runs under autocast, Eq. 7 outside it (its log-softmax stays float32)."""
        ids = batch["obj_id"].to(images.device)
        one_process = net is None or net is self.network
        with _autocast(images, autocast_dtype):
            out = self.network.logits(images, ids) if one_process else net(images, ids)
        target = batch["target"].to(images.device, non_blocking=True).float()  # (B, N, r, r)
        return heatmap_loss_from_logits(out, target) if one_process else heatmap_loss(out, target)

    def loss_floor(self, sigma: float) -> float:
        return target_entropy(float(sigma), self.network.n_keypoints)

    def evaluate(self, items: Sequence[Mapping], *, recursion: int, names: Mapping[int, str] | None = None,
                 symmetries: Mapping[int, torch.Tensor] | None = None, seed: int = 0, progress: bool = False
                 ) -> tuple[EvaluationResult, float]:
        """Heatmaps of the crops, then the protocol (:func:`kipode.evaluate.evaluate_cases`, dense at
        ``recursion``, Eq. 6); returns the result and the network's seconds."""
        names = names or {}
        t0 = time.perf_counter()
        images = torch.stack([torch.as_tensor(it["image"]) for it in items])
        ids = torch.tensor([int(it["obj_id"]) for it in items])
        log_h = predict_log_heatmaps(self.network, images, ids).cpu()  # (B, N, r, r)
        t_infer = time.perf_counter() - t0
        symmetries = symmetries or {}
        cases = [EvalCase(name=str(names.get(i, i)), log_heatmaps=lh,
                          keypoints=torch.as_tensor(self.keypoints[i]), K=torch.as_tensor(it["K"]),
                          t_est=torch.as_tensor(it["t_est"]), R=torch.as_tensor(it["R"]),
                          t=torch.as_tensor(it["t"] if "t" in it else it["t_est"]),
                          symmetries=symmetries.get(i))
                 for it, lh, i in zip(items, log_h, ids.tolist())]
        result = evaluate_cases(cases, recursion=recursion, progress=progress, dense_max=recursion, seed=seed)
        return result, t_infer


@dataclass
class IPDFMethod:
    """IPDF (Murphy et al. 2021) on kipode's encoder: its query loss and its own density.

    Args:
        network: the :class:`~kipode.baselines.ipdf.IPDF` network.
        queries_recursion: the HEALPix level of each training step's query grid.
    """

    network: ipdf.IPDF
    queries_recursion: int = 2
    card: ModelCard | None = None
    meta: dict = field(default_factory=dict, repr=False)
    name: ClassVar[str] = ipdf.IPDF.method
    uses_approximations: ClassVar[bool] = False

    @property
    def clock_key(self) -> str:
        """``"ipdf/<queries>"``: a step scores the truth and ``72 * 8**s`` grid rotations (``s``: the
        query level), and its cost grows with them."""
        return f"{self.name}/{72 * 8 ** self.queries_recursion + 1}"

    @classmethod
    def from_metadata(cls, network: ipdf.IPDF, meta: Mapping) -> IPDFMethod:
        args = meta.get("args") if isinstance(meta.get("args"), Mapping) else {}
        return cls(network, int(args.get("ipdf_queries_recursion", 2)), ModelCard.from_metadata(meta),
                   dict(meta))

    @classmethod
    def check_config(cls, config: TrainConfig) -> None:
        """Raise a ``ValueError`` naming the first bad IPDF option of a run (``ipdf_*``)."""
        for name in ("ipdf_hidden", "ipdf_layers"):
            if not isinstance(getattr(config, name), int) or getattr(config, name) < 1:
                raise ValueError(f"{name}: must be a positive int, got {getattr(config, name)!r}")
        if not isinstance(config.ipdf_frequencies, int) or config.ipdf_frequencies < 0:
            raise ValueError(f"ipdf_frequencies: must be an int >= 0, got {config.ipdf_frequencies!r}")
        if not isinstance(config.ipdf_queries_recursion, int) or not 0 <= config.ipdf_queries_recursion <= 3:
            raise ValueError(f"ipdf_queries_recursion: must be in 0..3, "
                             f"got {config.ipdf_queries_recursion!r}")
        if config.init_backbone or config.pretrained:
            raise ValueError("init_backbone, pretrained: only for method 'kipode' (IPDF starts from random "
                             "weights, as the comparison with Ki-Pode's first stage needs)")

    @classmethod
    def from_config(cls, network: ipdf.IPDF, config: TrainConfig, keypoints: dict) -> IPDFMethod:
        return cls(network, config.ipdf_queries_recursion)

    @classmethod
    def new(cls, obj_ids: Sequence[int], config: TrainConfig, keypoints: dict) -> IPDFMethod:
        net = ipdf.IPDF(sorted(obj_ids), width=config.width, hidden=config.ipdf_hidden,
                        layers=config.ipdf_layers, frequencies=config.ipdf_frequencies)
        return cls.from_config(net, config, keypoints)

    def loss(self, images: torch.Tensor, batch: Mapping, *, net: torch.nn.Module | None = None,
             autocast_dtype: torch.dtype | None = None) -> torch.Tensor:
        """IPDF's query loss of the batch (:func:`kipode.baselines.ipdf.batch_loss`: ``"obj_id"``,
        ``"K"``, ``"R"``), all of it under autocast (the loss casts the scores to float32)."""
        with _autocast(images, autocast_dtype):
            return ipdf.batch_loss(net if net is not None else self.network, images, batch,
                                   queries_recursion=self.queries_recursion)

    def loss_floor(self, sigma: float) -> None:
        return None

    def evaluate(self, items: Sequence[Mapping], *, recursion: int, names: Mapping[int, str] | None = None,
                 symmetries: Mapping[int, torch.Tensor] | None = None, seed: int = 0, progress: bool = False
                 ) -> tuple[EvaluationResult, float]:
        """The protocol on IPDF's own distributions (:func:`kipode.baselines.ipdf.evaluate_ipdf`)."""
        t0 = time.perf_counter()
        with _was_training(self.network):
            result = ipdf.evaluate_ipdf(self.network, items, recursion=recursion, names=names or {},
                                        symmetries=symmetries, seed=seed, progress=progress)
        return result, time.perf_counter() - t0


#: Each method's class by the name its checkpoints record.
METHODS: dict[str, Any] = {KiPodeMethod.name: KiPodeMethod, IPDFMethod.name: IPDFMethod}


def _method_class(name: str):
    if name not in METHODS:
        raise ValueError(f"method: unknown {name!r}; known: {sorted(METHODS)}")
    return METHODS[name]


def method_for(network: torch.nn.Module, **options) -> PoseMethod:
    """The method of a network (``network.method`` names it; a DDP wrapper's module is read).

    Args:
        network: a :class:`~kipode.model.KeypointUNet` or an IPDF network.
        **options: the method's own (Ki-Pode: ``keypoints``; IPDF: ``queries_recursion``).
    """
    network = getattr(network, "module", network)
    return _method_class(getattr(network, "method", ""))(network, **options)


def method_for_run(network: torch.nn.Module, config: TrainConfig, keypoints: dict) -> PoseMethod:
    """The method of a training run's network, with the run's options (``config``) and keypoints."""
    network = getattr(network, "module", network)
    return _method_class(getattr(network, "method", "")).from_config(network, config, keypoints)


def check_run_config(config: TrainConfig) -> TrainConfig:
    """Check a run's settings: TrainConfig's own (:meth:`TrainConfig.check`), then its method's options
    (``config.method``'s ``check_config``); raise a ``ValueError`` naming the first bad one; return it."""
    config.check()
    _method_class(config.method).check_config(config)
    return config


def new_method(config: TrainConfig, obj_ids: Sequence[int], keypoints: dict) -> PoseMethod:
    """The untrained method ``config.method`` names, for these objects (its network seeded by the
    caller's torch generator state)."""
    return _method_class(config.method).new(obj_ids, config, keypoints)


def load_method(path: str | Path | None = None, *, device: str | torch.device = "cpu") -> PoseMethod:
    """A trained method from its checkpoint (``None``: the shipped default model), in evaluation mode,
    with its :class:`ModelCard` (``.card``) and the checkpoint's metadata (``.meta``).

    Example:
        >>> m = load_method()  # doctest: +SKIP
        >>> m.name, m.card.objects  # doctest: +SKIP
        ('kipode', {1: 'box', 2: 'clamp', 3: 'can', 4: 'bowl', 5: 'mug'})

    Raises:
        FileNotFoundError, kipode.checkpoint.CheckpointError: as :func:`kipode.checkpoint.load_model`.
    """
    network, meta = load_model(path, device=device)
    return _method_class(network.method).from_metadata(network, meta)
