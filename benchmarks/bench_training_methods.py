"""Training and inference speed of the two methods on this machine: Ki-Pode's U-Net against IPDF.

Both networks at the shipped settings (width 0.5, 64 x 64 crops, batch 32, float32, the same
ResNet-18 encoder), on random crops, through :func:`kipode.train.train_step` (the loop's own step:
forward, loss, backward, AdamW). It prints training images/s of each and their ratio (IPDF / Ki-Pode,
the simple reference being Ki-Pode's own step), and the inference time per crop of each method's whole
path to a rotation distribution at recursion 3: the U-Net plus Eq. 6 over 36 864 rotations x 121
translations, and IPDF's encoder plus its MLP on the 36 864 rotations.

Training hours in ``data/models/README.md`` (IPDF beside Ki-Pode) are steps times the seconds per step
measured here, so both methods' curves are on one clock: this machine's two cores, float32.

Usage:
    .venv/bin/python benchmarks/bench_training_methods.py            # about a minute
    .venv/bin/python benchmarks/bench_training_methods.py --json data/models/reference_clock.json
    .venv/bin/python benchmarks/bench_training_methods.py --quick    # a smoke run

``--json`` writes the seconds per step with the machine that measured them (its CPU model and the
flags that decide its speed: AVX2, AVX512, AVX512-BF16, AMX), the torch version and the date: the
reference clock of the compute ledger (``data/models/README.md``) when run on quiet cores.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # idle OpenMP threads sleep (a shared 2-core machine)

import torch  # noqa: E402

from kipode._env import cpu_info  # noqa: E402
from kipode.baselines.ipdf import IPDF, predict_distributions  # noqa: E402
from kipode.distribution import rotation_distribution  # noqa: E402
from kipode.methods import IPDFMethod, KiPodeMethod  # noqa: E402
from kipode.model import KeypointUNet, predict_log_heatmaps  # noqa: E402
from kipode.so3 import random_rotations  # noqa: E402
from kipode.train import TrainState, train_step  # noqa: E402

OBJ_IDS = [1, 2, 3, 4, 5]


def batch(B: int, r: int, g: torch.Generator) -> dict:
    K = torch.tensor([[4 * r, 0, (r - 1) / 2], [0, 4 * r, (r - 1) / 2], [0, 0, 1]], dtype=torch.float32)
    target = torch.softmax(torch.randn(B, 16, r * r, generator=g), -1).view(B, 16, r, r)
    return {"image": torch.rand(B, 3, r, r, generator=g), "target": target, "K": K.expand(B, 3, 3),
            "R": random_rotations(B, generator=g), "obj_id": torch.tensor(OBJ_IDS * (B // 5 + 1))[:B]}


def time_steps(model, data: dict, steps: int, **options) -> float:
    """Seconds per training step, after one warm-up step."""
    model.to(memory_format=torch.channels_last)
    state = TrainState.start(model, lr=1e-4, weight_decay=0.0, total_steps=steps + 1,
                             steps_per_epoch=steps + 1)
    model.train()
    train_step(state, data, memory_format=torch.channels_last, **options)
    t0 = time.perf_counter()
    for _ in range(steps):
        train_step(state, data, memory_format=torch.channels_last, **options)
    return (time.perf_counter() - t0) / steps


def cpu_description() -> dict:
    """The CPU's model name and the instruction-set flags that set a training step's speed (Linux)."""
    model, flags = cpu_info() or (platform.processor() or platform.machine(), set())
    wanted = ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "bf16")
    return {"model": model, "cores": os.cpu_count(), "flags": [f for f in wanted if f in flags]}


def write_clock(path: str, rows, *, batch_size: int, crop_size: int, steps: int) -> None:
    """The seconds per training step of each network (``rows``: (label, ``PoseMethod.clock_key``,
    seconds)), with what measured them, as JSON (:func:`kipode.ledger.load_reference_clock` reads it)."""
    clock = {"about": "seconds per training step (float32, width 0.5) measured side by side: the reference "
                      "clock of data/models/README.md's compute ledger",
             "command": "benchmarks/bench_training_methods.py --json " + path,
             "date": datetime.date.today().isoformat(), "cpu": cpu_description(),
             "threads": torch.get_num_threads(), "torch": torch.__version__,
             "width": 0.5, "batch_size": batch_size, "crop_size": crop_size, "timed_steps": steps,
             "step_seconds": {key: round(s, 4) for _, key, s in rows},
             "labels": {key: label for label, key, _ in rows}}
    with open(path, "w", encoding="utf-8") as f:
        f.write(json.dumps(clock, indent=1) + "\n")
    print(f"wrote {path}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="a smoke run: few steps, recursion 1")
    p.add_argument("--json", default=None, metavar="OUT",
                   help="also write the step times here (the reference clock)")
    args = p.parse_args()
    steps, B, r, rec = (2, 10, 32, 1) if args.quick else (8, 32, 64, 3)
    g = torch.Generator().manual_seed(0)
    data = batch(B, r, g)
    torch.manual_seed(0)
    unet = KeypointUNet(OBJ_IDS, 16, width=0.5)
    s_unet = time_steps(unet, data, steps)
    rows = [("kipode U-Net (Eq. 7)", KiPodeMethod.clock_key, s_unet)]
    for q in (1, 2):
        torch.manual_seed(0)
        net = IPDF(OBJ_IDS, width=0.5)
        method = IPDFMethod(net, queries_recursion=q)
        rows.append((f"IPDF, {72 * 8**q + 1} queries", method.clock_key,
                     time_steps(net, data, steps, method=method)))
    print(f"training, batch {B}, {r} x {r} crops, width 0.5, float32, {torch.get_num_threads()} threads:")
    for name, _, s in rows:
        print(f"  {name:<24} {s:6.3f} s/step  {B / s:6.1f} images/s  ratio to the U-Net {s / s_unet:5.2f}")
    if args.json:
        write_clock(args.json, rows, batch_size=B, crop_size=r, steps=steps)

    # Inference: each method's whole path from a crop to its rotation distribution (one crop at a time).
    n = 2 if args.quick else 6
    images, ids, K = data["image"][:n], data["obj_id"][:n], data["K"][:n].double()
    kp = 0.03 * torch.randn(16, 3, generator=g, dtype=torch.float64)
    t_est = torch.tensor([0.0, 0.0, 0.6], dtype=torch.float64)
    unet.eval()
    t0 = time.perf_counter()
    for i in range(n):
        lh = predict_log_heatmaps(unet, images[i:i + 1], ids[i:i + 1])[0].double()
        rotation_distribution(lh, kp, K[i], t_est, recursion=rec)
    t_kipode = (time.perf_counter() - t0) / n
    ipdf = IPDF(OBJ_IDS, width=0.5)
    t0 = time.perf_counter()
    for i in range(n):
        predict_distributions(ipdf, images[i:i + 1], ids[i:i + 1], K[i:i + 1], recursion=rec)
    t_ipdf = (time.perf_counter() - t0) / n
    print(f"inference to a distribution at recursion {rec}, one crop at a time:")
    print(f"  kipode (U-Net + Eq. 6 x 121 translations) {1000 * t_kipode:7.0f} ms per crop")
    print(f"  IPDF (encoder + MLP on the grid)          {1000 * t_ipdf:7.0f} ms per crop  "
          f"ratio {t_ipdf / t_kipode:.2f}")


if __name__ == "__main__":
    main()
