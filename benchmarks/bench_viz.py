"""Time the Mollweide picture at recursion 5 against a naive scatter of every grid cell.

The naive reference draws all 2.36 M cells of recursion 5 with their alpha, as a direct port of
IPDF's plotting loop would; ``kipode.viz.plot_so3_distribution`` draws only the cells above
``threshold * P_max`` (at most ``max_points``). The distribution is a concentrated one, as a
trained model gives (a von-Mises-Fisher-like bump of width ~10 degrees), and a uniform one (the
worst case: every cell passes the threshold, so the cap does the work).

Run: ``.venv/bin/python benchmarks/bench_viz.py [--recursion 5] [--naive]``.
"""

from __future__ import annotations

import argparse
import io
import time

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from kipode.so3 import healpix_grid  # noqa: E402
from kipode.viz import _tilt_colors, mollweide_coordinates, plot_so3_distribution  # noqa: E402


def _png_seconds(fig) -> float:
    t = time.perf_counter()
    fig.savefig(io.BytesIO(), format="png", dpi=fig.dpi)
    plt.close(fig)
    return time.perf_counter() - t


def naive(grid: torch.Tensor, P: torch.Tensor) -> float:
    t = time.perf_counter()
    lon, lat, tilt = (c.numpy() for c in mollweide_coordinates(grid))
    colors = _tilt_colors(tilt)
    colors[:, 3] = (P / P.max()).numpy()
    fig = plt.figure(figsize=(6.4, 3.6), dpi=80)
    ax = fig.add_subplot(111, projection="mollweide")
    ax.scatter(lon, lat, s=1.0, c=colors, linewidths=0)
    return time.perf_counter() - t + _png_seconds(fig)


def kipode_plot(grid: torch.Tensor, P: torch.Tensor, R_true: torch.Tensor) -> float:
    t = time.perf_counter()
    fig = plot_so3_distribution(grid, P, rotation_true=R_true)
    return time.perf_counter() - t + _png_seconds(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recursion", type=int, default=5)
    ap.add_argument("--naive", action="store_true", help="also time the naive full scatter (slow)")
    args = ap.parse_args()
    t = time.perf_counter()
    grid = healpix_grid(args.recursion)
    print(f"grid recursion {args.recursion}: {grid.shape[0]} cells, built in {time.perf_counter() - t:.1f} s")
    centre = grid[grid.shape[0] // 3]
    cos = ((grid * centre).sum((-1, -2)) - 1) / 2
    cases = {"concentrated": torch.softmax(30.0 * cos, 0), "uniform": torch.full((grid.shape[0],), 1.0)}
    for name, P in cases.items():
        kipode_plot(grid, P, centre)  # warm-up (fonts, caches)
        k = min(kipode_plot(grid, P, centre) for _ in range(3))
        line = f"{name:>12}: kipode.viz {k * 1000:7.0f} ms"
        if args.naive:
            n = naive(grid, P)
            line += f"   naive full scatter {n * 1000:7.0f} ms   ratio {n / k:5.1f} x"
        print(line)


if __name__ == "__main__":
    main()
