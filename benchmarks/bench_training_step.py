"""Training throughput of Ki-Pode's loop on this machine: today's path against the step before it.

One training step as :func:`kipode.train.fit` runs it at the shipped setting (width 0.5, 64 x 64
crops, batch 32, float32, the crops read in this process): a batch of 32 augmented crops from a
small rendered BOP dataset (the loader, its targets included), then forward, Eq. 7, backward and
AdamW. The simple reference is the step as it was before issue 29 (the targets as the exponential
of a per-pixel log-softmax, the network's log-heatmaps into Eq. 7, AdamW's foreach update). The
code changes are switched on in turn, cumulatively, up to today's path; the options of a run, and
one change that was tried and dropped, are each measured on top of today's:

    reference          the step before issue 29
    + targets          the Gaussian targets as an outer product of two 1-D weights (kipode.data.crops)
    + fused AdamW      AdamW's fused CPU kernel (TrainState.start)
    today              + Eq. 7 from the head's scores by logsumexp, no log-heatmap tensor (train_step)
    today + allocator  glibc keeps freed blocks (mallopt: mmap threshold 32 MB, trim threshold 1 GB);
                       tried, and dropped from fit when it measured slower
    today + 1 worker   the crops made by one DataLoader worker process beside the step
                       (``TrainConfig.workers = 1``)
    today + bf16       bfloat16 autocast (``--precision bf16``), fast on CPUs with AVX512-BF16 or AMX
                       and emulated (slow) on others; a numerical change, not the same arithmetic
    today + bf16 + 1 worker  both options

Each variant runs in its own process (the allocator setting cannot be undone), the variants
interleaved over the repeats so a busy spell of the machine falls on all of them; the figure is the
fastest repeat's images per second, and the ratio is against the reference of the same run.

The loss check: 20 steps of the reference, of today's path and of today's in bfloat16 from the same
seed on the same batches, and the reference again on one thread (the same arithmetic summed in
another order), so each difference can be read beside the drift that rounding alone causes.

Usage (nothing else running on the machine):
    .venv/bin/python benchmarks/bench_training_step.py            # about 10 minutes on 2 cores
    .venv/bin/python benchmarks/bench_training_step.py --quick    # a smoke run
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import subprocess
import sys
import tempfile
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # idle OpenMP threads sleep (a shared 2-core machine)

import torch  # noqa: E402

import kipode.data.crops as crops  # noqa: E402
from kipode.config import TrainConfig  # noqa: E402
from kipode.data.loading import EpochSampler, make_loader  # noqa: E402
from kipode.data.training_set import make_datasets  # noqa: E402
from kipode.model import KeypointUNet, heatmap_loss  # noqa: E402
from kipode.train import TrainState, train_step  # noqa: E402

#: Each variant's switches: old targets, foreach AdamW, Eq. 7 from the log-heatmaps (all three: the
#: reference), glibc's allocator settings, a loader worker, bfloat16 autocast.
VARIANTS = {
    "reference": dict(old_targets=True, foreach=True, old_loss=True),
    "+ targets": dict(foreach=True, old_loss=True),
    "+ fused AdamW": dict(old_loss=True),
    "today": dict(),
    "today + allocator": dict(allocator=True),
    "today + 1 worker": dict(workers=1),
    "today + bf16": dict(bf16=True),
    "today + bf16 + 1 worker": dict(bf16=True, workers=1),
}
OBJECTS = ["box", "clamp", "can", "bowl", "mug"]


def old_gaussian_heatmaps(points_2d, size: int, sigma: float = 1.0) -> torch.Tensor:
    """The targets before issue 29: the exponential of the per-pixel log-softmax, ``(*, N, r, r)``."""
    pts = torch.as_tensor(points_2d, dtype=torch.float64)
    return crops.gaussian_log_heatmaps(pts, size, sigma).exp().to(torch.float32)


def reference_step(state: TrainState, batch: dict) -> float:
    """One float32 step on the CPU as :func:`kipode.train.train_step` ran it before issue 29 (the
    network's log-heatmaps into Eq. 7); returns the loss in nats."""
    images = batch["image"].float().contiguous(memory_format=torch.channels_last)
    loss = heatmap_loss(state.model(images, batch["obj_id"]), batch["target"].float())
    state.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    state.optimizer.step()
    state.scheduler.step()
    state.step += 1
    return float(loss.detach())


def run_variant(variant: str, data_dir: str, steps: int, threads: int) -> dict:
    """Time ``steps`` loader-plus-step iterations of ``variant`` (after 2 warm-up steps) in this
    process; returns ``{"s_per_step", "s_data", "losses"}``: seconds per iteration, the part of it
    spent making the batch, and the losses of every step (warm-up included)."""
    torch.set_num_threads(threads)
    switch = VARIANTS[variant]
    if switch.get("old_targets"):
        crops.gaussian_heatmaps = old_gaussian_heatmaps  # crop_record looks it up at call time
    if switch.get("allocator"):  # glibc's M_MMAP_THRESHOLD (-3) and M_TRIM_THRESHOLD (-1)
        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt(-3, 32 * 1024 * 1024)
        libc.mallopt(-1, 1 << 30)
    config = TrainConfig(dataset="synthetic", out=data_dir, objects=OBJECTS, images_per_object=64,
                         val_images_per_object=0, crop_size=64, progress=False, augment=True)
    train_set, _, _, _ = make_datasets(config, log=lambda _: None)
    sampler = EpochSampler(len(train_set), 0, batch_size=32)
    torch.manual_seed(0)
    model = KeypointUNet(sorted({int(r.obj_id) for r in train_set.records}), 16, width=0.5)
    model.to(memory_format=torch.channels_last).train()
    state = TrainState.start(model, lr=2e-3, weight_decay=1e-4, total_steps=steps + 2,
                             steps_per_epoch=steps + 2)
    if switch.get("foreach"):  # AdamW's foreach update, as TrainState.start built it before issue 29
        state.optimizer = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=1e-4, fused=False)
        state.scheduler = torch.optim.lr_scheduler.LambdaLR(
            state.optimizer, state.scheduler.lr_lambdas[0])
    loader = make_loader(train_set, sampler, workers=switch.get("workers", 0))  # a worker lives on
    losses, times, data_times, epoch = [], [], [], 0
    while len(losses) < steps + 2:
        sampler.set_epoch(epoch)
        batches = iter(loader)
        while len(losses) < steps + 2:
            t0 = time.perf_counter()
            batch = next(batches, None)
            if batch is None:
                break
            data_times.append(time.perf_counter() - t0)
            if switch.get("old_loss"):
                loss = reference_step(state, batch)
            else:
                loss = train_step(state, batch, memory_format=torch.channels_last,
                                  autocast_dtype=torch.bfloat16 if switch.get("bf16") else None)
            times.append(time.perf_counter() - t0)
            losses.append(loss)
        epoch += 1
    return {"s_per_step": sum(times[2:]) / steps, "s_data": sum(data_times[2:]) / steps, "losses": losses}


def in_subprocess(variant: str, data_dir: str, steps: int, threads: int) -> dict:
    out = subprocess.run([sys.executable, __file__, "--child", variant, "--data", data_dir,
                          "--steps", str(steps), "--threads", str(threads)],
                         check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="a smoke run: 3 timed steps, one repeat")
    p.add_argument("--repeats", type=int, default=3, help="processes per variant (the fastest counts)")
    p.add_argument("--child", choices=list(VARIANTS), help=argparse.SUPPRESS)
    p.add_argument("--data", help=argparse.SUPPRESS)
    p.add_argument("--steps", type=int, default=12, help="timed steps per process")
    p.add_argument("--threads", type=int, default=2, help=argparse.SUPPRESS)
    p.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=list(VARIANTS), metavar="NAME",
                   help="time only these (the reference is always timed)")
    p.add_argument("--no-loss-check", action="store_true", help="skip the 20-step loss comparison")
    args = p.parse_args()
    if args.child:
        print(json.dumps(run_variant(args.child, args.data, args.steps, args.threads)))
        return
    steps, repeats = (3, 1) if args.quick else (args.steps, args.repeats)
    with tempfile.TemporaryDirectory() as tmp:
        chosen = ["reference"] + [v for v in args.variants if v != "reference"]
        best = {v: {"s_per_step": float("inf")} for v in chosen}
        for _ in range(repeats):
            for v in chosen:  # interleaved: a busy spell of the machine falls on every variant
                got = in_subprocess(v, tmp, steps, 2)
                best[v] = min(best[v], got, key=lambda r: r["s_per_step"])
        ref = best["reference"]["s_per_step"]
        print(f"training loop, batch 32, 64 x 64 crops, width 0.5, float32, 2 threads, crops read in the "
              f"process; fastest of {repeats} processes x {steps} steps:")
        for v in chosen:
            s, d = best[v]["s_per_step"], best[v]["s_data"]
            print(f"  {v:<23} {s:6.3f} s/step (batch {d:5.3f} s, step {s - d:5.3f} s)  "
                  f"{32 / s:6.1f} images/s  speed-up {ref / s:5.2f}x")
        if args.no_loss_check:
            return
        n = 3 if args.quick else 20
        ref = in_subprocess("reference", tmp, n - 2, 2)["losses"]
        print(f"loss over {n} steps from one seed on the same batches, |x - reference| / reference:")
        for label, variant, threads in (("today", "today", 2), ("today + bf16", "today + bf16", 2),
                                        ("reference on 1 thread (rounding alone)", "reference", 1)):
            got = in_subprocess(variant, tmp, n - 2, threads)["losses"]
            rel = [abs(x - y) / abs(x) for x, y in zip(ref, got)]
            print(f"  {label:<40} first step {rel[0]:.1e}, largest {max(rel):.1e} "
                  f"(step {rel.index(max(rel)) + 1}); final loss {got[-1]:.4f} (reference {ref[-1]:.4f})")


if __name__ == "__main__":
    main()
