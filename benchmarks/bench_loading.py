"""Training throughput with 0 and 2 DataLoader workers, and with 1 and 2 processes (torchrun).

Two figures per setting:

* loader: crops per second of the data path alone (decode, the crop protocol, augmentations, the
  Gaussian targets, collate), read through :func:`kipode.data.loading.make_loader` with 0 or 2
  worker processes, no network;
* train: the training images per second that ``python -m kipode train`` reports at its end
  (``done: ... training img/s``: the data and the optimisation steps together, the global batch
  over all processes), one process or ``torchrun --nproc_per_node=2`` (gloo; each process one
  thread, torchrun's default; one process gets ``--threads``).

Every run trains the same model (width 0.5, 64 px crops, batch 32, bfloat16 off) on the same
synthetic data, rendered once into ``OUT/synthetic``; the first steps (warm-up) are in the mean.
Numbers from a shared machine are contaminated by whatever else runs there: say so beside them.

Usage:
    .venv/bin/python benchmarks/bench_loading.py                     # about 10 minutes on 2 cores
    .venv/bin/python benchmarks/bench_loading.py --steps 6 --images-per-object 20   # a smoke run
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import time
from pathlib import Path

# Idle OpenMP threads sleep instead of spinning (as `make test` sets it): on a shared 2-core machine
# spinning threads made every parallel op many times slower. Must be set before torch starts OpenMP.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def loader_rate(config, workers: int, batches: int) -> float:
    """Crops per second of the data path alone, ``workers`` worker processes, after one warm-up batch."""
    from kipode.data.loading import EpochSampler, make_loader
    from kipode.data.training_set import make_datasets

    train_set, _, _, _ = make_datasets(config, log=lambda s: None)
    sampler = EpochSampler(len(train_set), config.seed, batch_size=config.batch_size)
    loader = make_loader(train_set, sampler, workers=workers, seed=config.seed)
    n, t0, epoch = 0, None, 0
    while n < batches * config.batch_size:
        sampler.set_epoch(epoch)
        for batch in loader:
            if t0 is None:  # the first batch pays for starting the workers
                t0 = time.perf_counter()
                continue
            n += batch["image"].shape[0]
            if n >= batches * config.batch_size:
                break
        epoch += 1
    return n / (time.perf_counter() - t0)


def train_rate(common: list[str], out: Path, workers: int, processes: int, threads: int) -> float:
    """``training img/s`` of one ``kipode train`` run (one process, or torchrun with ``processes``)."""
    out.mkdir(parents=True, exist_ok=True)
    link = out / "synthetic"
    if not link.exists():
        link.symlink_to(Path("..") / "synthetic", target_is_directory=True)  # the data rendered once
    args = ["-m", "kipode", "train", *common, "--out", str(out), "--workers", str(workers)]
    if processes == 1:
        cmd = [sys.executable, *args, "--threads", str(threads)]
    else:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={processes}",
               *args]
    env = dict(os.environ, KIPODE_QUICK="0", KIPODE_COMPILE="0")
    run = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if run.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{run.stderr[-3000:]}")
    m = re.search(r"done: \d+ steps in [\d.]+ min; ([\d.]+) training img/s", run.stderr + run.stdout)
    if m is None:
        raise RuntimeError(f"no 'done:' line in the output of {' '.join(cmd)}")
    return float(m.group(1))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="runs/bench_loading", help="work folder (default: %(default)s)")
    p.add_argument("--images-per-object", type=int, default=60, help="default: %(default)s")
    p.add_argument("--steps", type=int, default=30, help="training steps per run (default: %(default)s)")
    p.add_argument("--threads", type=int, default=2,
                   help="torch threads of one process (default: %(default)s)")
    p.add_argument("--loader-batches", type=int, default=20, help="batches timed per loader run")
    args = p.parse_args()

    import torch

    from kipode.config import TrainConfig
    from kipode.data.training_set import make_datasets

    out = Path(args.out)
    config = TrainConfig(out=str(out / "data"), images_per_object=args.images_per_object,
                         val_images_per_object=2, batch_size=32, crop_size=64, width=0.5, progress=False)
    (out / "data").mkdir(parents=True, exist_ok=True)
    make_datasets(config, log=print)  # renders out/data/synthetic once
    print(f"torch {torch.__version__}, {os.cpu_count()} CPUs; batch 32, 64 px crops, width 0.5, fp32")
    torch.set_num_threads(args.threads)
    for workers in (0, 2):
        print(f"loader   workers {workers}: {loader_rate(config, workers, args.loader_batches):7.1f} crops/s",
              flush=True)
    common = ["--dataset", "synthetic", "--images-per-object", str(args.images_per_object),
              "--val-images-per-object", "2", "--batch-size", "32", "--crop-size", "64", "--width", "0.5",
              "--max-steps", str(args.steps), "--epochs", "100", "--val-every", "0", "--precision", "fp32",
              "--log-every", "10", "--checkpoint-minutes", "60", "--no-progress"]
    for processes, workers in [(1, 0), (1, 2), (2, 0), (2, 2)]:
        folder = out / "data" / f"p{processes}w{workers}"
        rate = train_rate(common, folder, workers, processes, args.threads)
        print(f"train    processes {processes}, workers {workers}: {rate:7.1f} training img/s", flush=True)


if __name__ == "__main__":
    main()
