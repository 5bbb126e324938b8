"""Throughput of the keypoint U-Net on this machine: training and inference images per second.

Run: ``.venv/bin/python benchmarks/bench_model.py [--threads 2] [--sizes 64 96] [--widths 1 0.5]``.
Prints one line per (crop size, width): parameters, float32 MB, train img/s (forward + backward +
AdamW step, batch 32) and inference img/s (eval, no grad, batch 64). The figures depend on the
load of the machine: other processes sharing the cores lower them.
"""

from __future__ import annotations

import argparse
import time

import torch

from kipode.model import KeypointUNet, count_parameters, heatmap_loss


def bench(size: int, width: float, *, batch: int = 32, n_objects: int = 5, seconds: float = 6.0) -> dict:
    torch.manual_seed(0)
    net = KeypointUNet(list(range(1, n_objects + 1)), 16, width=width)
    opt = torch.optim.AdamW(net.parameters(), 1e-3)
    x = torch.rand(batch, 3, size, size)
    ids = torch.randint(1, n_objects + 1, (batch,))
    target = torch.softmax(torch.randn(batch, 16, size * size), -1).reshape(batch, 16, size, size)

    def step():
        loss = heatmap_loss(net(x, ids), target)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    step()  # warm-up
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        step()
        n += batch
    train = n / (time.perf_counter() - t0)
    net.eval()
    xi = torch.rand(64, 3, size, size)
    idi = torch.randint(1, n_objects + 1, (64,))
    with torch.no_grad():
        net(xi, idi)
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds / 2:
            net(xi, idi)
            n += 64
    infer = n / (time.perf_counter() - t0)
    params = count_parameters(net)
    return {"size": size, "width": width, "params": params, "mb32": params * 4 / 1e6, "train": train,
            "infer": infer}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--sizes", type=int, nargs="+", default=[64, 96])
    p.add_argument("--widths", type=float, nargs="+", default=[1.0, 0.5])
    p.add_argument("--seconds", type=float, default=6.0)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    print(f"threads={args.threads}  torch {torch.__version__}")
    for size in args.sizes:
        for width in args.widths:
            r = bench(size, width, seconds=args.seconds)
            print(f"crop {r['size']:3d}  width {r['width']:.2f}  params {r['params'] / 1e6:6.2f} M  "
                  f"({r['mb32']:5.1f} MB fp32)  train {r['train']:6.1f} img/s  infer {r['infer']:7.1f} img/s",
                  flush=True)


if __name__ == "__main__":
    main()
