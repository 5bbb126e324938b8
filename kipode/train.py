"""Training the keypoint network: the loop, its resumable state, and validation with meanLL.

The scheme:

* Settings: a :class:`kipode.config.TrainConfig` (the command line's options; :func:`quick_config`
  for seconds-long runs). Data: :func:`kipode.data.training_set.make_datasets` turns it into crops.
  :func:`fit` itself takes any ``Dataset`` whose items are dicts with ``"image"``
  ``(3, r, r)`` in ``[0, 1]``, ``"target"`` ``(N, r, r)`` and ``"obj_id"``; validation items also
  need ``"K"``, ``"R"`` and ``"t_est"``.
* State and step: a :class:`TrainState` holds what training changes (model, optimizer, schedule,
  gradient scaler, counters, history); :func:`train_step` does one optimisation step: the loss of
  Eq. 7 (:func:`kipode.model.heatmap_loss`), AdamW, a linear warm-up then a cosine decay of the
  learning rate over all steps.
* Order: epoch ``e`` visits the crops in a permutation drawn from a generator seeded with
  ``(seed, e)``, so a resumed run sees exactly the batches the uninterrupted run would have
  (:mod:`kipode.data.loading`, also with ``workers`` DataLoader processes: items are seeded).
* Processes: under ``torchrun --nproc_per_node=K`` the network is wrapped in
  ``DistributedDataParallel`` (:mod:`kipode.distributed`); ``batch_size`` stays the global batch,
  each process taking ``batch_size / K`` crops of it; rank 0 alone logs (the loss averaged over
  the processes), validates and writes the files. Batch-norm statistics are per process.
* Validation: every ``val_every`` steps and at each epoch's end, the paper's metric through the
  evaluation protocol (:func:`kipode.evaluate.evaluate_cases`: meanLL of the true rotation at
  its nearest HEALPix cell) on a small fixed set of crops, per object and averaged over objects.
* Checkpoints: ``<out>/last.pt`` (weights + optimizer, scheduler, scaler and RNG states, the
  history) every ``checkpoint_minutes`` and at each epoch's end, written atomically;
  ``<out>/model.pt`` (weights and metadata only) at each epoch's end and at the finish.
  ``resume=True`` continues from ``last.pt`` at the same step with the same optimizer state and
  RNG; without a ``last.pt`` it starts afresh.
* Records: ``<out>/history.json`` and ``<out>/loss_curve.png`` (:func:`kipode.viz.plot_history`:
  training loss and validation meanLL against the step), training and inference images per second.
* Precision (``precision``): ``"auto"`` is float16 autocast with a gradient scaler on CUDA and
  float32 elsewhere; ``"fp16"`` is the same float16 path, asked for explicitly (CUDA only);
  ``"bf16"`` is bfloat16 autocast (no scaler: bfloat16 has float32's range), about twice as fast
  as float32 on CPUs with AMX or AVX512-BF16 units; ``"fp32"`` turns mixed precision off. The
  weights, the optimizer and the log-softmax of the heatmaps stay float32. On the CPU the network
  runs in the channels-last memory layout (oneDNN's fast path).

The synthetic data's seeds (``TRAIN_SEED_OFFSET``, ``VAL_SEED_OFFSET``) are those of
:mod:`kipode.data.training_set`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch.utils.data import Dataset

from kipode import distributed
from kipode._env import cpu_has_native_bf16
from kipode._io import atomic_write_text
from kipode._rng import rng_state, seed_everything, set_rng_state
from kipode.checkpoint import (
    check_same_network,
    export_model,
    init_backbone_from_checkpoint,
    init_from_checkpoint,
    load_checkpoint,
    model_metadata,
    save_checkpoint,
    training_budget,
)
from kipode.config import TrainConfig, quick_config
from kipode.data.loading import EpochSampler, make_loader
from kipode.data.training_set import TRAIN_SEED_OFFSET, VAL_SEED_OFFSET, make_datasets
from kipode.methods import PoseMethod, check_run_config, method_for, method_for_run, new_method
from kipode.model import KeypointUNet, load_imagenet_weights

__all__ = [
    "TrainConfig",
    "quick_config",
    "TrainState",
    "train_step",
    "fit",
    "train",
    "validate",
    "TRAIN_SEED_OFFSET",
    "VAL_SEED_OFFSET",
]

# ----------------------------------------------------------------------------- helpers


def _lr_factor(step: int, total: int, warmup: int) -> float:
    """Linear warm-up to 1, then cosine decay to 0.02 at ``total``."""
    if step < warmup:
        return (step + 1) / warmup
    p = min(1.0, (step - warmup) / max(1, total - warmup))
    return 0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * p))


def _resolve_device(name: str) -> torch.device:
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device: {name!r} asked for, but torch.cuda.is_available() is False")
    if name == "mps" and not (hasattr(torch.backends, "mps") and torch.backends.mps.is_available()):
        raise ValueError("device: 'mps' asked for, but torch.backends.mps.is_available() is False")
    return distributed.local_device(torch.device(name))  # under torchrun: cuda -> cuda:LOCAL_RANK


def _precision(device: torch.device, precision: str) -> tuple[bool, torch.dtype | None]:
    """``(use_scaler, autocast_dtype)`` of a precision setting on a device (``None``: float32)."""
    if precision == "fp16" and device.type != "cuda":
        raise ValueError(f"precision: 'fp16' (float16 autocast with a gradient scaler) needs CUDA; on "
                         f"{device.type} use 'bf16' or 'fp32'")
    use_amp = device.type == "cuda" and precision in ("auto", "fp16")  # float16 needs the gradient scaler
    if precision == "bf16":
        return use_amp, torch.bfloat16
    return use_amp, torch.float16 if use_amp else None


def _last_checkpoint(config: TrainConfig) -> Path:
    """``<out>/last.pt``: the resume state :func:`fit` writes and ``resume=True`` continues from."""
    return Path(config.out) / "last.pt"


# ----------------------------------------------------------------------------- the state of a run


@dataclass
class TrainState:
    """What training changes, and what ``last.pt`` holds to continue it exactly.

    The random generators are the process's global ones (torch's, numpy's legacy one and
    Python's ``random``): :meth:`save` records their states and :meth:`restore` sets them back.

    Attributes:
        model: the network being trained.
        optimizer: AdamW over the model's parameters.
        scheduler: the learning-rate schedule (warm-up, then cosine decay over ``total_steps``).
        scaler: the float16 gradient scaler (disabled unless float16 autocast on CUDA).
        total_steps: steps of the whole run.
        steps_per_epoch: full batches per pass over the training set.
        step: optimisation steps done.
        epoch: completed passes over the training set.
        step_in_epoch: steps done in the current epoch.
        history: the run's record (see :func:`fit`).
        net: what the step runs the batch through when it is not ``model`` itself: under torchrun
            the ``DistributedDataParallel`` wrapper of ``model`` (:func:`kipode.distributed.wrap`);
            ``None`` in a single process.
    """

    model: KeypointUNet
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    scaler: torch.amp.GradScaler
    total_steps: int
    steps_per_epoch: int
    step: int = 0
    epoch: int = 0
    step_in_epoch: int = 0
    history: dict = field(default_factory=dict)
    net: torch.nn.Module | None = None

    @classmethod
    def start(cls, model: KeypointUNet, *, lr: float, weight_decay: float, total_steps: int,
              steps_per_epoch: int, use_scaler: bool = False, history: dict | None = None) -> TrainState:
        """A fresh state at step 0 for ``model`` (on its device already): AdamW at peak rate ``lr``,
        a warm-up of ``max(1, min(200, total_steps // 20))`` steps, the float16 gradient scaler
        enabled by ``use_scaler`` (CUDA only), and ``history`` as the record."""
        warmup = max(1, min(200, total_steps // 20))
        # The fused kernel updates every tensor in one pass (CPU and CUDA); the same AdamW to rounding.
        device = next(model.parameters()).device
        fused = True if device.type in ("cpu", "cuda") else None
        opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay, fused=fused)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: _lr_factor(s, total_steps, warmup))
        scaler = torch.amp.GradScaler("cuda", enabled=use_scaler)
        return cls(model, opt, sched, scaler, total_steps, steps_per_epoch, history=history or {})

    @property
    def epoch_progress(self) -> float:
        """Epochs done, fractional: ``epoch + step_in_epoch / steps_per_epoch``."""
        return self.epoch + self.step_in_epoch / self.steps_per_epoch

    def save(self, path: str | Path, meta: dict) -> Path:
        """Write the weights, ``meta`` and the training state (optimizer, schedule, scaler, RNG,
        counters) to ``path`` atomically: the ``last.pt`` that :meth:`restore` reads.

        Args:
            path: the checkpoint file.
            meta: the metadata (:func:`kipode.checkpoint.model_metadata`, with the history).

        Returns:
            ``path``.
        """
        training = {"optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                    "scaler": self.scaler.state_dict() if self.scaler.is_enabled() else None,
                    "rng": rng_state(), "step": self.step, "epoch": self.epoch,
                    "step_in_epoch": self.step_in_epoch, "total_steps": self.total_steps}
        return save_checkpoint(path, self.model, meta, training=training)

    def restore(self, path: str | Path, *, crop_size: int, log: Callable[[str], None] = print) -> None:
        """Continue from a ``last.pt``: weights, optimizer, schedule, scaler, RNG, counters, history.

        Args:
            path: a checkpoint written by :meth:`save`.
            crop_size: this run's crop side in pixels.
            log: where the warning about a changed number of steps goes.

        Raises:
            ValueError: the file holds no training state, or another network
                (:func:`kipode.checkpoint.check_same_network`).
        """
        path = Path(path)
        ckpt = load_checkpoint(path, map_location="cpu")
        meta, tr = ckpt["meta"], ckpt["training"]
        if tr is None:
            raise ValueError(f"{path}: holds no training state (optimizer, step) to resume from")
        check_same_network(meta, path, self.model, crop_size)
        if tr.get("total_steps") != self.total_steps:
            log(f"warning: the run had {tr.get('total_steps')} steps in all, now {self.total_steps}: "
                "the learning-rate schedule changes")
        self.model.load_state_dict(ckpt["state_dict"])  # copied into the parameters, device kept
        self.optimizer.load_state_dict(tr["optimizer"])
        self.scheduler.load_state_dict(tr["scheduler"])
        if tr.get("scaler") and self.scaler.is_enabled():
            self.scaler.load_state_dict(tr["scaler"])
        set_rng_state(tr["rng"])
        self.step, self.epoch = int(tr["step"]), int(tr["epoch"])
        self.step_in_epoch = int(tr["step_in_epoch"])
        self.history = meta.get("history", self.history)


def train_step(state: TrainState, batch: Mapping, *, autocast_dtype: torch.dtype | None = None,
               memory_format: torch.memory_format = torch.contiguous_format,
               method: PoseMethod | None = None) -> float:
    """One optimisation step on one batch: the loss of Eq. 7 (IPDF: its query loss), backward,
    AdamW, the schedule.

    The model runs in the mode it is in (:func:`fit` keeps it in training mode); ``state.step``
    and ``state.step_in_epoch`` advance by one (ending an epoch is the caller's).

    Args:
        state: the run's state.
        batch: collated crops: ``"image"`` ``(B, 3, r, r)`` in ``[0, 1]``, ``"target"``
            ``(B, N, r, r)`` (each channel sums to 1), ``"obj_id"`` ``(B,)``; moved to the model's device.
        autocast_dtype: run the network under ``torch.autocast`` in this dtype (``torch.float16``
            or ``torch.bfloat16``); ``None``: float32.
        memory_format: the images' memory layout (``torch.channels_last`` on the CPU).
        method: the method whose loss is taken (:mod:`kipode.methods`; default: the one of
            ``state.model`` with its default options). An IPDF batch also needs ``"K"`` and ``"R"``.

    Returns:
        The batch's loss in nats (before the step).

    Raises:
        FloatingPointError: the loss is NaN or infinite.
    """
    model, opt, scaler = state.model if state.net is None else state.net, state.optimizer, state.scaler
    device = next(model.parameters()).device
    images = batch["image"].to(device, non_blocking=True).float()
    images = images.contiguous(memory_format=memory_format)  # (B, 3, r, r)
    method = method or method_for(state.model)
    loss = method.loss(images, batch, net=model, autocast_dtype=autocast_dtype)
    if not torch.isfinite(loss):
        raise FloatingPointError(f"loss became {float(loss)} at step {state.step}; lower --lr")
    opt.zero_grad(set_to_none=True)
    scaler.scale(loss).backward()
    scaler.step(opt)
    scaler.update()
    state.scheduler.step()
    state.step += 1
    state.step_in_epoch += 1
    return float(loss.detach())


# ----------------------------------------------------------------------------- validation


def validate(method: PoseMethod, items: Sequence[dict], *, recursion: int = 2,
             names: dict | None = None) -> dict:
    """The paper's metric on a few crops: meanLL per object and averaged over objects.

    The method scores the crops with the evaluation protocol (:meth:`kipode.methods.PoseMethod.evaluate`,
    Ki-Pode's heatmaps and Eq. 6 on the grid computed densely, IPDF's own density) at ``recursion``.

    Args:
        method: the method (:func:`kipode.methods.method_for` of a network and its keypoints).
        items: crop dicts with ``"image"`` ``(3, r, r)``, ``"obj_id"``, ``"K"`` ``(3, 3)``, ``"R"``
            ``(3, 3)``, ``"t_est"`` ``(3,)`` metres and optionally ``"t"`` (the log-likelihood only
            reads ``R`` and ``t_est``).
        recursion: HEALPix recursion of the rotation grid (paper: 3).
        names: optional ``{obj_id: name}`` for the per-object keys.

    Returns:
        ``{"mean_ll": float, "mean_ll_ci": [lo, hi], "objects": {name: float}, "n": int,
        "seconds": float, "infer_images_per_s": float}`` (the interval: bootstrap 95 %, crops
        resampled within objects).

    Raises:
        ValueError: for an empty ``items``, or a NaN or infinite log-likelihood.
    """
    if len(items) == 0:
        raise ValueError("items: the validation set is empty")
    t0 = time.perf_counter()
    result, t_infer = method.evaluate(items, recursion=recursion, names=names or {})
    return {"mean_ll": float(result.mean_ll), "mean_ll_ci": result.mean_ll_interval().to_json(),
            "objects": result.per_object_mean_ll(), "n": len(items), "seconds": time.perf_counter() - t0,
            "infer_images_per_s": len(items) / max(t_infer, 1e-9)}


# ----------------------------------------------------------------------------- the loop


@dataclass(frozen=True)
class _Run:
    """What stays fixed while :func:`fit` runs: its options, outputs, validation set and log."""

    config: TrainConfig
    method: PoseMethod
    out: Path
    keypoints: dict
    names: dict
    val_items: Sequence[dict]
    args: dict
    log: Callable[[str], None]
    started: float  # time.monotonic() when this process started training
    seconds_before: float  # training seconds of the run before a resume
    main: bool = True  # this process writes the files and validates (rank 0 under torchrun)
    images: int | None = None  # distinct training images
    init_meta: dict | None = None  # the metadata of the checkpoint the run started from

    def meta(self, state: TrainState, **extra) -> dict:
        c = self.config
        init_path = c.init or c.init_backbone or None
        init_args = (self.init_meta or {}).get("args") or {}
        budget = training_budget(steps=state.step, batch_size=c.batch_size, images=self.images,
                                 seconds=self.seconds(), precision=c.precision, init=self.init_meta,
                                 init_path=init_path, same_images=init_args.get("dataset") == c.dataset)
        return model_metadata(state.model, self.keypoints, crop_size=c.crop_size, names=self.names,
                              sigma=float(c.sigma), step=state.step, epoch=state.epoch,
                              step_in_epoch=state.step_in_epoch, history=state.history, args=self.args,
                              budget=budget, **extra)

    def seconds(self) -> float:
        return self.seconds_before + time.monotonic() - self.started


def _distinct_images(train_set: Dataset) -> int | None:
    """The number of distinct ``(scene_id, im_id)`` images behind a crop dataset's records (``None``
    when its records do not say)."""
    records = getattr(train_set, "records", None)
    try:
        return len({(int(r.scene_id), int(r.im_id)) for r in records})
    except (AttributeError, TypeError):
        return None


def _write_last(state: TrainState, run: _Run) -> None:
    if not run.main:
        return
    state.save(run.out / "last.pt", run.meta(state))
    atomic_write_text(run.out / "history.json", json.dumps(state.history, indent=1))


def _write_model(state: TrainState, run: _Run, *, final: bool = False, plot: bool = True) -> None:
    if not run.main:
        return
    save_checkpoint(run.out / "model.pt", state.model, run.meta(state, final=final))
    if plot and run.config.plot:
        from kipode.viz_history import plot_history

        plot_history(state.history, run.out / "loss_curve.png", **state.model.plot_labels)


def _run_validation(state: TrainState, run: _Run) -> None:
    if not run.val_items or not run.main:
        return
    try:
        res = validate(run.method, run.val_items, recursion=run.config.val_recursion, names=run.names)
    except Exception as err:  # noqa: BLE001 - a failing metric must not end a long training run
        run.log(f"validation failed at step {state.step} ({type(err).__name__}: {err}); training goes on")
        return
    state.history["val"].append({"step": state.step, "epoch": state.epoch_progress,
                                 "mean_ll": res["mean_ll"], "objects": res["objects"]})
    state.history["infer_images_per_s"] = res["infer_images_per_s"]
    per = "  ".join(f"{k} {v:+.2f}" for k, v in res["objects"].items())
    run.log(f"[val] step {state.step}: meanLL {res['mean_ll']:+.3f} (recursion {run.config.val_recursion}, "
            f"{res['n']} crops, {res['seconds']:.1f} s)  {per}")


def _log_train(state: TrainState, run: _Run, bar, *, loss: float, images_per_s: float) -> None:
    lr = state.scheduler.get_last_lr()[0]
    state.history["train"].append({"step": state.step, "epoch": state.epoch_progress, "loss": loss, "lr": lr,
                                   "images_per_s": images_per_s})
    state.history["train_images_per_s"] = images_per_s
    bar.set_postfix(loss=f"{loss:.2f}", img_s=f"{images_per_s:.1f}")
    run.log(f"step {state.step}/{state.total_steps} epoch {state.epoch_progress:.2f} loss {loss:.3f} "
            f"lr {lr:.2e} {images_per_s:.1f} img/s")


def _train_epochs(state: TrainState, run: _Run, train_set: Dataset, bar, **step_options) -> None:
    """Step until ``state.total_steps``: log, validate and write checkpoints on the way."""
    config = run.config
    last_ckpt = last_plot = time.monotonic()
    imgs_timed, time_timed = 0, 0.0
    running, running_n = 0.0, 0
    ctx = distributed.context()  # this process's slice of every global batch (all of it alone)
    sampler = EpochSampler(len(train_set), config.seed, batch_size=config.batch_size, rank=ctx.rank,
                           world=ctx.world)
    loader = make_loader(train_set, sampler, workers=config.workers, seed=config.seed,
                         pin_memory=next(state.model.parameters()).device.type == "cuda")
    while state.step < state.total_steps:
        sampler.set_epoch(state.epoch, state.step_in_epoch)
        t_batch = time.perf_counter()
        for batch in loader:
            running += train_step(state, batch, **step_options)
            running_n += 1
            imgs_timed += batch["image"].shape[0] * ctx.world
            time_timed += time.perf_counter() - t_batch
            bar.update(1)
            if state.step % config.log_every == 0 or state.step == state.total_steps:
                _log_train(state, run, bar, loss=distributed.mean(running / running_n),  # over processes
                           images_per_s=imgs_timed / max(time_timed, 1e-9))
                running, running_n = 0.0, 0
            epoch_done = state.step_in_epoch >= state.steps_per_epoch
            if epoch_done:
                state.epoch += 1
                state.step_in_epoch = 0
            state.history["seconds"] = run.seconds()
            if (config.val_every and state.step % config.val_every == 0) or epoch_done \
                    or state.step == state.total_steps:
                _run_validation(state, run)
                state.model.train()
            if state.step >= state.total_steps:
                return  # fit writes the final checkpoints
            if epoch_done or time.monotonic() - last_ckpt > 60 * config.checkpoint_minutes:
                _write_last(state, run)
                last_ckpt = time.monotonic()
                if epoch_done:
                    plot = time.monotonic() - last_plot > 60  # drawing takes seconds
                    _write_model(state, run, plot=plot)
                    last_plot = time.monotonic() if plot else last_plot
            t_batch = time.perf_counter()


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

    check_run_config(config)
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    ctx = distributed.setup(config.device)  # torchrun's K processes, or rank 0 of 1 without it
    log = (log or (lambda s: tqdm.write(s, file=sys.stderr))) if ctx.main else (lambda s: None)
    device = _resolve_device(config.device)
    use_scaler, autocast_dtype = _precision(device, config.precision)
    if device.type == "cpu" and autocast_dtype == torch.bfloat16 and cpu_has_native_bf16() is False:
        log("warning: precision 'bf16' on a CPU without native bfloat16 (no avx512_bf16 / amx_bf16 flag): "
            "it is emulated, many times slower than float32; give --precision fp32")
    # NHWC is oneDNN's native layout for convolutions: ~20 % faster training on the CPU, same maths.
    memory_format = torch.channels_last if device.type == "cpu" else torch.contiguous_format
    model.to(device, memory_format=memory_format)
    steps_per_epoch = len(train_set) // config.batch_size
    if steps_per_epoch < 1:
        raise ValueError(f"batch_size: {config.batch_size} is larger than the training set "
                         f"({len(train_set)} crops)")
    total_steps = steps_per_epoch * config.epochs
    if config.max_steps is not None:
        total_steps = min(total_steps, config.max_steps)
    method = method_for_run(model, config, keypoints)  # the loss, its floor and validation
    history = {"train": [], "val": [], "val_recursion": config.val_recursion,
               # Entropy of the discretised 2-D Gaussian targets, summed over the keypoints.
               "entropy_floor": method.loss_floor(config.sigma),
               "train_images_per_s": None, "infer_images_per_s": None, "seconds": 0.0}
    state = TrainState.start(model, lr=config.lr, weight_decay=config.weight_decay, total_steps=total_steps,
                             steps_per_epoch=steps_per_epoch, use_scaler=use_scaler, history=history)
    last_path = _last_checkpoint(config)
    if config.resume and last_path.is_file():
        state.restore(last_path, crop_size=config.crop_size, log=log)
        log(f"resumed from {last_path} at step {state.step} (epoch {state.epoch}, step {state.step_in_epoch} "
            f"of {steps_per_epoch})")
    elif config.resume:
        log(f"--resume: no checkpoint at {last_path} yet, starting afresh")
    init_path = config.init or config.init_backbone
    run = _Run(config, method, out, keypoints, names or {}, val_items or [],
               json.loads(json.dumps(dataclasses.asdict(config), default=str)), log,
               started=time.monotonic(), seconds_before=float(state.history.get("seconds", 0.0)),
               main=ctx.main, images=_distinct_images(train_set),
               init_meta=load_checkpoint(init_path)["meta"] if init_path else None)

    if state.step >= total_steps:
        log(f"nothing to do: the run is complete at step {state.step} of {total_steps}")
        state.history["step"], state.history["epoch"] = state.step, state.epoch_progress
        _write_model(state, run, final=True)
        distributed.barrier()
        return state.history

    model.train()
    state.net = distributed.wrap(model, device)  # under torchrun: DDP, gradients averaged over processes
    bar = tqdm(total=total_steps, initial=state.step, desc="train", unit="step", dynamic_ncols=True,
               mininterval=1.0 if sys.stderr.isatty() else 60.0, file=sys.stderr,
               disable=not config.progress or not ctx.main)
    try:
        _train_epochs(state, run, train_set, bar, autocast_dtype=autocast_dtype, memory_format=memory_format,
                      method=method)
    finally:
        bar.close()
    state.history["seconds"] = run.seconds()
    state.history["step"], state.history["epoch"] = state.step, state.epoch_progress
    _write_last(state, run)
    _write_model(state, run, final=True)
    distributed.barrier()  # the others read what rank 0 wrote (a recipe's next stage starts from it)
    log(f"done: {state.step} steps in {state.history['seconds'] / 60:.1f} min; "
        f"{state.history['train_images_per_s']:.1f} training img/s; checkpoints in {out}")
    return state.history


def train(config: TrainConfig, log: Callable[[str], None] | None = None) -> dict:
    """Make the datasets and the network ``config`` describes and train it (``python -m kipode train``).

    ``config`` is taken as it is: quick mode's settings are made by :func:`quick_config` (the command
    line uses it under ``--quick``, ``KIPODE_QUICK=1`` or ``CI=true``, the options given winning).
    Under torchrun, rank 0 writes the synthetic data while the others wait.

    Returns:
        The history dict of :func:`fit`, plus ``"out"`` (the output folder) and ``"export"``.
    """
    from tqdm.auto import tqdm

    check_run_config(config)
    ctx = distributed.setup(config.device)
    log = (log or (lambda s: tqdm.write(s, file=sys.stderr))) if ctx.main else (lambda s: None)
    if config.threads:
        torch.set_num_threads(config.threads)
    seed_everything(config.seed)
    t0 = time.perf_counter()
    with distributed.main_first():  # the synthetic data is written once, by rank 0
        train_set, val_items, keypoints, names = make_datasets(config, log=log)
    log(f"{len(train_set)} training crops, {len(val_items)} validation crops, objects "
        f"{[names[i] for i in sorted(keypoints)]} ({time.perf_counter() - t0:.1f} s)")
    seed_everything(config.seed)
    model = new_method(config, sorted(keypoints), keypoints).network
    if config.pretrained:
        load_imagenet_weights(model, config.pretrained)
    if config.init_backbone and not (config.resume and _last_checkpoint(config).is_file()):
        init_meta = init_backbone_from_checkpoint(model, config.init_backbone)
        log(f"init: encoder and decoder from {config.init_backbone} (its objects "
            f"{[o['name'] for o in init_meta['objects']]}); the head starts afresh")
    if config.init:
        if config.resume and _last_checkpoint(config).is_file():
            log(f"init: {config.init} is not used, the run resumes from {_last_checkpoint(config)}")
        else:
            init_meta = init_from_checkpoint(model, config.init, crop_size=config.crop_size,
                                             keypoints=keypoints)
            log(f"init: weights from {config.init} (trained {init_meta.get('step', '?')} steps)")
    history = fit(model, train_set, config, keypoints=keypoints, val_items=val_items, names=names, log=log)
    result = dict(history, out=str(config.out), export=None)
    if config.export and ctx.main:
        clock_key = method_for_run(model, config, keypoints).clock_key  # its step on the reference clock
        result["export"] = str(export_model(Path(config.out) / "model.pt", config.export, half=config.half,
                                            clock_key=clock_key))
        log(f"exported the model to {config.export}")
    return result
