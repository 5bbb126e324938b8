"""Checkpoints of the keypoint network: a state_dict of tensors plus JSON metadata, safe to load.

A checkpoint is one file written by ``torch.save`` holding only plain containers, strings,
numbers and tensors, so it is read back with ``torch.load(weights_only=True)``: no pickled code
is ever executed. Its top level is a dict:

* ``"format"``: the string ``"kipode-checkpoint"``; ``"format_version"``: int, 1;
* ``"meta"``: a JSON string with ``objects`` (``[{"name", "obj_id"}]``, in head-block order),
  ``keypoints`` (``{obj_id: [[x, y, z], ...]}``, metres, object frame), ``n_keypoints``,
  ``crop_size``, ``width``, ``sigma``, ``kipode_version``, ``dtype``, and what training adds
  (``step``, ``epoch``, ``history``, ``args``, ...);
* ``"state_dict"``: the model's tensors (float32, or float16 when saved with ``half=True``;
  loaded back as float32);
* ``"training"`` (optional): the optimizer, scheduler, scaler and RNG states ``--resume`` needs.

Writes are atomic: the file goes to a temporary name in the same folder and is moved over the
old one with ``os.replace``, so an interrupted save leaves the previous checkpoint intact.
Reading checks everything and raises :class:`CheckpointError` (a ``ValueError``) naming the file
for a truncated or corrupted file, a file that is not a kipode checkpoint, or one whose tensors do
not fit the architecture its metadata describes.

Runs built on a checkpoint: :func:`check_same_network` (the architecture, objects and crop size
match), :func:`init_from_checkpoint` (start a fine-tuning run from trained weights) and
:func:`export_model` (copy a trained model, with its loss curve and history, for shipping).

The shipped default model lives at ``data/models/default.pt`` in the repository (found next to
the ``kipode`` package, i.e. ``Path(kipode.__file__).parents[1] / "data/models/default.pt"``); the
environment variable ``KIPODE_DEFAULT_MODEL`` points elsewhere. ``load_model()`` without a path
loads it.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from kipode import __version__
from kipode._io import atomic_path, atomic_write_text
from kipode.baselines.ipdf import IPDF
from kipode.data.crops import target_entropy
from kipode.ledger import load_reference_clock, reference_clock_path, with_reference_seconds
from kipode.model import KeypointUNet

__all__ = [
    "CheckpointError",
    "FORMAT",
    "FORMAT_VERSION",
    "default_model_path",
    "names_from_meta",
    "check_objects_match",
    "init_backbone_from_checkpoint",
    "save_checkpoint",
    "load_checkpoint",
    "load_model",
    "model_metadata",
    "keypoints_from_meta",
    "training_budget",
    "check_same_network",
    "init_from_checkpoint",
    "export_model",
]

FORMAT = "kipode-checkpoint"
FORMAT_VERSION = 1
DEFAULT_MODEL_NAME = "default.pt"
_REQUIRED_META = ("objects", "crop_size", "width")
#: The network class of each method a checkpoint can name (``meta["method"]``). Each class says what
#: its metadata holds besides the common fields (``REQUIRED_META``), builds itself from it
#: (``from_metadata``) and writes its fields (``method_metadata``): no method is special-cased here.
NETWORKS = {cls.method: cls for cls in (KeypointUNet, IPDF)}


def _missing_meta(meta: Mapping) -> list[str]:
    """The keys ``meta`` lacks for its method (``"kipode"`` when it names none)."""
    method = meta.get("method", KeypointUNet.method)
    if method not in NETWORKS:
        return [f"method (one of {sorted(NETWORKS)}, got {method!r})"]
    return [k for k in _REQUIRED_META + NETWORKS[method].REQUIRED_META if k not in meta]


class CheckpointError(ValueError):
    """A checkpoint file is unreadable, corrupted, truncated, or does not match what it claims."""


def default_model_path() -> Path:
    """Where the shipped default model lives: ``$KIPODE_DEFAULT_MODEL`` or ``<repo>/data/models/default.pt``.

    Example:
        >>> default_model_path().parts[-3:]
        ('data', 'models', 'default.pt')
    """
    env = os.environ.get("KIPODE_DEFAULT_MODEL")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[1] / "data" / "models" / DEFAULT_MODEL_NAME


def model_metadata(model, keypoints: dict | None, *, crop_size: int, names: dict | None = None,
                   **extra: Any) -> dict:
    """The metadata dict of a model: the method, the architecture, the objects and their keypoints.

    Args:
        model: the network: a ``KeypointUNet`` (``"method": "kipode"``) or an IPDF network
            (:class:`kipode.baselines.ipdf.IPDF`: ``"method": "ipdf"``, its options under ``"ipdf"``,
            no keypoints).
        keypoints: ``{obj_id: (N, 3) keypoints in metres}`` for every id of ``model.obj_ids``
            (not read for IPDF).
        crop_size: the crop side ``r`` the network was trained on.
        names: optional ``{obj_id: name}``.
        **extra: anything JSON-serialisable to add (step, epoch, history, args, ...).

    Returns:
        A JSON-serialisable dict.
    """
    names = names or {}
    objects = [{"name": str(names.get(i, f"obj_{i:06d}")), "obj_id": int(i)} for i in model.obj_ids]
    own = model.method_metadata(keypoints)  # keypoints for Ki-Pode, the MLP's options for IPDF
    meta = {"method": model.method, "objects": objects, **own, "crop_size": int(crop_size),
            "width": model.width, "kipode_version": __version__, "torch_version": torch.__version__}
    meta.update(extra)
    return meta


def training_budget(*, steps: int, batch_size: int, images: int | None, seconds: float,
                    precision: str, init: Mapping | None = None, init_path: str | None = None,
                    same_images: bool = False) -> dict:
    """A model's training budget, as its checkpoint records it (``meta["budget"]``; issue 30's ledger).

    ``run`` is this run's own: ``steps``, ``crops_seen`` (steps times the global batch), ``images``
    (distinct training images, ``None`` when unknown), ``seconds`` on the machine that trained it
    and the ``precision``. ``total`` adds the budget of the checkpoint the run started from
    (``init``: that checkpoint's metadata; its ``budget["total"]``), so a staged model's budget
    covers all its stages: ``None`` when the starting checkpoint records none (``init_budget_known``
    says which). ``init`` names that checkpoint's file (``init_path``), never a temporary folder.
    Distinct images add up across stages unless they read the same images (``same_images``: one
    dataset folder that the stages extend, as the default recipe's do), where the larger count holds.

    Example:
        >>> b = training_budget(steps=100, batch_size=32, images=50, seconds=60.0, precision="bf16")
        >>> b["run"]["crops_seen"], b["total"]["steps"], b["init"]
        (3200, 100, None)
    """
    run = {"steps": int(steps), "crops_seen": int(steps) * int(batch_size),
           "images": None if images is None else int(images), "seconds": float(seconds),
           "precision": str(precision)}
    budget = {"run": run, "init": None if init_path is None else Path(init_path).name,
              "init_budget_known": True, "total": dict(run)}
    if init_path is not None:
        before = (init or {}).get("budget", {}).get("total") if isinstance(init, Mapping) else None
        if before is None:
            budget.update(init_budget_known=False, total=None)
        else:
            budget["total"] = {k: (None if before.get(k) is None or run[k] is None else before[k] + run[k])
                               for k in ("steps", "crops_seen", "images", "seconds")}
            if same_images and budget["total"]["images"] is not None:
                budget["total"]["images"] = max(before["images"], run["images"])
            budget["total"]["precision"] = run["precision"] if before.get("precision") == run["precision"] \
                else "mixed"
    return budget


def keypoints_from_meta(meta: dict) -> dict[int, torch.Tensor]:
    """``{obj_id: (N, 3) float32 tensor}`` from a checkpoint's metadata (metres, object frame).

    Raises:
        ValueError: when ``meta`` has no ``"keypoints"`` (it is not a kipode checkpoint's metadata).
    """
    kp = meta.get("keypoints") if isinstance(meta, Mapping) else None
    if not kp:
        raise ValueError("meta: has no 'keypoints' (obj_id -> (N, 3)); is it a kipode checkpoint's metadata?")
    return {int(k): torch.tensor(v, dtype=torch.float32) for k, v in kp.items()}


def names_from_meta(meta: Mapping | None) -> dict[int, str]:
    """``{obj_id: name}`` from a checkpoint's metadata (``{}`` for ``None`` or no objects).

    Reads a checkpoint's ``"objects"`` list (``[{"name", "obj_id"}, ...]``) or a plain
    ``{obj_id: name}`` mapping.

    Example:
        >>> names_from_meta({"objects": [{"name": "box", "obj_id": 1}]})
        {1: 'box'}
    """
    objs = meta.get("objects") if isinstance(meta, Mapping) else None
    if isinstance(objs, Mapping):
        return {int(k): str(v) for k, v in objs.items()}
    if isinstance(objs, Sequence):
        return {int(o["obj_id"]): str(o["name"]) for o in objs if isinstance(o, Mapping)}
    return {}


def check_objects_match(meta: Mapping, names: Mapping[int, str], *, where: str = "checkpoint") -> None:
    """Raise unless a checkpoint knows every object of a dataset, by obj_id and by name.

    A model's heatmap channels belong to its own objects and keypoints: evaluating it on another
    dataset's objects that happen to share obj_ids (LM-O's ape is obj_id 1, like kipode's box)
    would be a silent mapping onto the wrong object.

    Args:
        meta: the checkpoint's metadata (its ``"objects"``).
        names: the dataset's ``{obj_id: name}`` (e.g. from :func:`kipode.data.bop.dataset_objects`).
        where: the checkpoint's name, for the message.

    Raises:
        ValueError: naming the obj_ids the checkpoint does not serve, or those whose names differ.

    Example:
        >>> meta = {"objects": [{"name": "box", "obj_id": 1}]}
        >>> check_objects_match(meta, {1: "box"})
        >>> try:
        ...     check_objects_match(meta, {1: "ape", 5: "can"})
        ... except ValueError as err:
        ...     print("[5] are not among them" in str(err), "{1: 'ape'}" in str(err))
        True True
    """
    theirs = names_from_meta(meta)
    missing = sorted(set(names) - set(theirs))
    other = sorted(i for i in names if i in theirs and str(names[i]) != theirs[i]
                   and not str(names[i]).startswith("obj_"))  # an unnamed dataset object: ids decide
    if missing or other:
        parts = []
        if missing:
            parts.append(f"the dataset's objects {missing} are not among them")
        if other:
            parts.append(f"obj_ids {other} are other objects there ({ {i: names[i] for i in other} })")
        raise ValueError(f"{where}: serves objects {theirs}; " + ", and ".join(parts))


def save_checkpoint(path: str | Path, model: KeypointUNet, meta: dict, *, training: dict | None = None,
                    half: bool = False) -> Path:
    """Write a checkpoint atomically (temporary file + ``os.replace``).

    Args:
        path: the file to write; its folder is created.
        model: the network whose ``state_dict`` is saved.
        meta: JSON-serialisable metadata (see :func:`model_metadata`); must hold ``objects``,
            ``keypoints``, ``n_keypoints``, ``crop_size`` and ``width``.
        training: optional resume state (optimizer, scheduler, RNG, ...): plain containers and tensors.
        half: store floating tensors as float16 (halves the file; loaded back as float32).

    Returns:
        The path written.
    """
    path = Path(path)
    missing = _missing_meta(meta)
    if missing:
        raise ValueError(f"meta: missing keys {missing}")
    meta = dict(meta, dtype="float16" if half else "float32", format_version=FORMAT_VERSION)
    try:
        meta_json = json.dumps(meta, allow_nan=False)
    except (TypeError, ValueError) as err:
        raise ValueError(f"meta: must be JSON-serialisable without NaN ({err})") from err
    state = {}
    for k, v in model.state_dict().items():
        v = v.detach().cpu()
        state[k] = v.half() if half and v.is_floating_point() else v.clone()
    payload = {"format": FORMAT, "format_version": FORMAT_VERSION, "meta": meta_json, "state_dict": state}
    if training is not None:
        payload["training"] = training
    with atomic_path(path, fsync=True) as tmp:
        torch.save(payload, tmp)
    return path


def load_checkpoint(path: str | Path, *, map_location: str | torch.device = "cpu") -> dict:
    """Read and check a checkpoint file with ``torch.load(weights_only=True)``.

    Args:
        path: the file.
        map_location: where tensors go.

    Returns:
        ``{"meta": dict, "state_dict": dict of float32 tensors, "training": dict or None}``.

    Raises:
        FileNotFoundError: naming the file.
        CheckpointError: for a truncated, corrupted or foreign file, naming it and what is wrong.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint: no file at {path}")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # noqa: BLE001 - every failure here means the file can't be trusted
        raise CheckpointError(f"{path}: cannot be read as a kipode checkpoint; the file is truncated, "
                              f"corrupted or not a safe torch file ({type(err).__name__}: {err})") from err
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        kind = type(payload).__name__
        raise CheckpointError(f"{path}: not a kipode checkpoint (expected a dict with format={FORMAT!r}, "
                              f"got a {kind}{' without that key' if isinstance(payload, dict) else ''})")
    version = payload.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format version {version!r}; this kipode reads "
                              f"version {FORMAT_VERSION}")
    try:
        meta = json.loads(payload["meta"])
    except (KeyError, TypeError, json.JSONDecodeError) as err:
        raise CheckpointError(f"{path}: the metadata is missing or not valid JSON ({err})") from err
    if isinstance(meta, dict):
        # checkpoints written before IPDF existed are Ki-Pode's
        meta.setdefault("method", KeypointUNet.method)
    missing = _missing_meta(meta)
    if missing:
        raise CheckpointError(f"{path}: the metadata lacks {missing}")
    state = payload.get("state_dict")
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(f"{path}: 'state_dict' must be a dict of tensors")
    state = {k: v.float() if v.dtype == torch.float16 else v for k, v in state.items()}
    return {"meta": meta, "state_dict": state, "training": payload.get("training")}


def load_model(path: str | Path | None = None, *, device: str | torch.device = "cpu"
               ) -> tuple[KeypointUNet, dict]:
    """Build the network a checkpoint describes and load its weights, in evaluation mode.

    Args:
        path: a checkpoint file; ``None`` loads the shipped default model (:func:`default_model_path`).
        device: where the model goes.

    Returns:
        ``(model, meta)``: the :class:`~kipode.model.KeypointUNet` (or, for a checkpoint whose
        ``meta["method"]`` is ``"ipdf"``, the :class:`kipode.baselines.ipdf.IPDF` network) and the
        metadata dict (objects, keypoints, crop size, width, training step, ...;
        :func:`keypoints_from_meta` turns its keypoints into tensors).

    Raises:
        FileNotFoundError: no such file (for the default model: says how to train one).
        CheckpointError: the file is damaged or its tensors do not fit its metadata.
    """
    if path is None:
        path = default_model_path()
        if not path.is_file():
            raise FileNotFoundError(f"the shipped default model is missing at {path}; train one with "
                                    "`python -m kipode train --out DIR` (see data/models/README.md) "
                                    "or pass a checkpoint path")
    ckpt = load_checkpoint(path)
    meta = ckpt["meta"]
    try:
        model = NETWORKS[meta["method"]].from_metadata(meta)
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"{path}: the metadata does not describe a valid network ({err})") from err
    try:
        model.check_metadata(meta)
    except ValueError as err:
        raise CheckpointError(f"{path}: {err}") from err
    own = model.state_dict()
    missing = sorted(set(own) - set(ckpt["state_dict"]))
    unexpected = sorted(set(ckpt["state_dict"]) - set(own))
    wrong = [k for k in own if k in ckpt["state_dict"] and own[k].shape != ckpt["state_dict"][k].shape]
    if missing or unexpected or wrong:
        detail = (f"missing {missing[:4]}, unexpected {unexpected[:4]}, "
                  f"wrong shape {[(k, tuple(ckpt['state_dict'][k].shape)) for k in wrong[:3]]}")
        raise CheckpointError(f"{path}: the tensors do not match the network its metadata describes "
                              f"({meta['method']}, width={meta['width']}, {len(model.obj_ids)} objects, "
                              f"{model.architecture()}): {detail}")
    model.load_state_dict(ckpt["state_dict"])
    for k, v in model.state_dict().items():
        if v.is_floating_point() and not bool(torch.isfinite(v).all()):
            raise CheckpointError(f"{path}: tensor {k} holds NaN or infinite values")
    model.to(device).eval()
    return model, meta


# ----------------------------------------------------------------------------- runs built on a checkpoint


def check_same_network(meta: dict, path: str | Path, model: KeypointUNet, crop_size: int) -> None:
    """Raise a ``ValueError`` naming ``path`` unless its checkpoint has ``model``'s architecture,
    objects and crop size.

    Args:
        meta: the checkpoint's metadata.
        path: the checkpoint's file (named in the error).
        model: the network of this run.
        crop_size: this run's crop side in pixels.

    Raises:
        ValueError: naming the first of the method, ``crop_size``, ``width``, ``n_keypoints`` (IPDF:
            its options) and the object ids that differs, with the checkpoint's value and this run's.
    """
    theirs = meta.get("method", KeypointUNet.method)
    if theirs != model.method:
        raise ValueError(f"{path}: is a {theirs} network, this run trains {model.method}")
    for key, want in (("crop_size", crop_size), ("width", model.width), *model.architecture().items()):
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

    Args:
        model: the network to load the weights into (in place).
        path: a kipode checkpoint (``model.pt`` or ``last.pt``).
        crop_size: this run's crop side in pixels.
        keypoints: ``{obj_id: (N, 3)}`` this run's keypoints, metres; must equal the checkpoint's
            to within 1e-6.

    Returns:
        The checkpoint's metadata.

    Raises:
        ValueError: naming ``path`` and what differs from this run.
    """
    path = Path(path)
    ckpt = load_checkpoint(path, map_location="cpu")
    meta = ckpt["meta"]
    check_same_network(meta, path, model, crop_size)
    theirs = keypoints_from_meta(meta)
    for i, kp in keypoints.items():
        if not torch.allclose(theirs[int(i)], torch.as_tensor(kp, dtype=torch.float32), atol=1e-6):
            raise ValueError(f"{path}: object {i}'s keypoints differ from this run's")
    model.load_state_dict(ckpt["state_dict"])
    return meta


def init_backbone_from_checkpoint(model: KeypointUNet, path: str | Path) -> dict:
    """Load a trained model's encoder and decoder into ``model``, whatever objects either serves.

    The per-object head (``head.*``: N channels per object) is left as it is, so a network for new
    objects (a real dataset's) starts from features learnt on others. The widths must match.

    Args:
        model: the network to load the weights into (in place).
        path: a kipode checkpoint.

    Returns:
        The checkpoint's metadata.

    Raises:
        ValueError: naming ``path`` when its width or keypoint count differs from ``model``'s.
    """
    path = Path(path)
    ckpt = load_checkpoint(path, map_location="cpu")
    meta = ckpt["meta"]
    for key, want in (("width", model.width), ("n_keypoints", model.n_keypoints)):
        if meta[key] != want:
            raise ValueError(f"{path}: was trained with {key}={meta[key]}, this run has {want}")
    trunk = {k: v for k, v in ckpt["state_dict"].items() if not k.startswith("head.")}
    missing, unexpected = model.load_state_dict(trunk, strict=False)
    if unexpected or any(not k.startswith("head.") for k in missing):
        raise ValueError(f"{path}: its network differs beyond the head (missing {missing}, "
                         f"unexpected {unexpected})")
    return meta


def _repo_relative(args):
    """A run's arguments with the absolute paths inside this repository made relative to it, and those
    outside it cut to their file name: a shipped model's metadata names ``data/models/default.pt``
    and ``init_c10.pt``, never a folder (a temporary one, say) of the machine that trained it."""
    if not isinstance(args, Mapping):
        return args
    repo = Path(__file__).resolve().parents[1]
    out = {}
    for key, value in args.items():
        if isinstance(value, str) and os.path.isabs(value):
            try:
                value = Path(value).resolve().relative_to(repo).as_posix()
            except ValueError:  # outside the repository: its folder means nothing on another machine
                value = Path(value).name
        out[key] = value
    return out


def export_model(src: str | Path, dst: str | Path, *, half: bool = False,
                 clock_key: str | None = None) -> Path:
    """Copy a trained ``model.pt`` to ``dst`` (optionally float16), with ``<stem>_loss_curve.png`` and
    ``<stem>_history.json`` beside it.

    When the metadata records the targets' ``sigma`` and the history an ``entropy_floor``, the
    floor is recomputed from that sigma with :func:`~kipode.data.crops.target_entropy` (the exact
    entropy of the discretised targets), in the shipped metadata and the history file alike.

    Args:
        src: the trained checkpoint.
        dst: the ``.pt`` file to write; its folder is created.
        half: store the weights as float16.
        clock_key: the method's name on the reference clock (``PoseMethod.clock_key``), to write the
            budget's hours on that clock; ``None``: none written.

    The run's arguments that are absolute paths are written relative to the repository when inside
    it, else as their file name (no folder of the training machine is shipped). The training budget
    (``meta["budget"]``) gains its hours on the reference clock (:func:`kipode.ledger.with_reference_seconds`)
    when a ``clock_key`` is given and ``data/models/reference_clock.json`` times that network at the
    model's setting (width 0.5, 64 px, batch 32).

    Returns:
        ``dst``.
    """
    from kipode.viz_history import plot_history

    dst = Path(dst)
    model, meta = load_model(src)
    meta = dict(meta, args=_repo_relative(meta.get("args")))
    if clock_key is not None and meta.get("budget") is not None and reference_clock_path().is_file():
        try:
            meta["budget"] = with_reference_seconds(meta["budget"], clock_key, meta, load_reference_clock())
        except ValueError:
            pass  # a network the clock did not time (another width or crop size): no clock figure to give
    history = dict(meta.get("history", {}))
    if "sigma" in meta and history.get("entropy_floor") is not None:  # a heatmap loss's floor (Eq. 7)
        history["entropy_floor"] = target_entropy(float(meta["sigma"]), model.n_keypoints)
        meta = dict(meta, history=history)
    save_checkpoint(dst, model, meta, half=half)
    plot_history(history, dst.with_name(f"{dst.stem}_loss_curve.png"), **model.plot_labels)
    atomic_write_text(dst.with_name(f"{dst.stem}_history.json"), json.dumps(history, indent=1))
    return dst
