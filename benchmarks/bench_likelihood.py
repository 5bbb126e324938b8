"""Benchmark of the likelihood engine on the paper's setting (section 4), against a naive version.

The paper normalises recursion 3 x 11 x 11 translations = 4.46 M poses (N = 16 keypoints,
r = 128 px heatmaps) in about 100 ms on a GTX 1080 Ti. This script times, in one run:

* naive: every pose built explicitly, its keypoints projected with ``kipode.camera``, the
  heatmaps read by bilinear interpolation with four gathers, summed, log-sum-exp over the
  translations (chunked over rotations so that it fits in memory);
* the engine, eager and under ``torch.compile`` (with the compile time), each with the default
  number of threads and with one thread;
* a callable approximation (``approx=coupled_by_hand``, Eq. 6 written as ``log_p.mean(-1)``) eager
  and compiled, and the robust one compiled, as speed ratios to the built-in's compiled path in the
  same run (the bar: a context-free callable at least 1/2 as fast), and the per-crop entropy weights
  in the fused kernel, with its agreement to the built-in
  (to 1e-5 in log density);
* recursion 5 dense (2.4 M rotations x 121 translations) with its peak extra memory, and the
  coarse-to-fine path from recursion 3, with its log-likelihood error at the truth.

It prints the figures and checks that every path agrees with the naive one (to 1e-4 in log density).

Usage:
    .venv/bin/python benchmarks/bench_likelihood.py           # the full run (a few minutes)
    .venv/bin/python benchmarks/bench_likelihood.py --quick   # a smoke run at recursion 2
"""

from __future__ import annotations

import argparse
import math
import os
import time

# Idle OpenMP threads sleep instead of spinning (as `make test` sets it): on a shared 2-core machine
# spinning threads made every parallel op many times slower. Must be set before torch starts OpenMP.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

from kipode import so3  # noqa: E402
from kipode.approximations import EntropyWeighted, Robust  # noqa: E402
from kipode.camera import project, transform_points  # noqa: E402
from kipode.distribution import LOG_UNIFORM, refined_rotation_distribution, rotation_distribution  # noqa: E402
from kipode.likelihood import MIN_LOG_PROB, grid_log_likelihood, translation_grid  # noqa: E402

N, R_PX, STEPS, EXTENT = 16, 128, 11, 0.010


def scene(seed: int = 0):
    """A crop of an object ~12 cm across at 0.7 m, with network-like heatmaps around its keypoints."""
    g = torch.Generator().manual_seed(seed)
    kp = torch.randn(N, 3, generator=g) * torch.tensor([0.05, 0.035, 0.025])
    kp = kp * (0.06 / kp.norm(dim=-1).max())
    R_true = so3.random_rotations(1, generator=g)[0]
    t_true = torch.tensor([0.01, -0.02, 0.7])
    K = torch.tensor([[600.0, 0.0, 63.5], [0.0, 600.0, 63.5], [0.0, 0.0, 1.0]])
    uv = project(transform_points(R_true, t_true, kp), K) + torch.randn(N, 2, generator=g)  # a bit off
    ar = torch.arange(R_PX, dtype=torch.float32)
    yy, xx = torch.meshgrid(ar, ar, indexing="ij")
    d2 = (xx - uv[:, 0, None, None]) ** 2 + (yy - uv[:, 1, None, None]) ** 2
    logits = torch.logaddexp(-d2 / (2 * 1.5**2), -d2 / (2 * 12.0**2) - 4.0)  # a peak with broad tails
    h = torch.log_softmax(logits.flatten(1), -1).view(N, R_PX, R_PX)
    t_est = t_true + torch.tensor([0.004, -0.003, 0.006])
    return h, kp, K, R_true, t_est


def naive_log_marginal(h, kp, K, grid, t_est, chunk: int = 256):
    """``log sum_t exp((1/N) sum_i log p_i)`` with every pose built and projected explicitly."""
    n, r, _ = h.shape
    floor = h.reshape(n, -1).amin(-1).clamp(min=MIN_LOG_PROB)
    H = torch.maximum(h, floor[:, None, None])
    tg = translation_grid(t_est, STEPS, EXTENT)  # (T, 3)
    ch = torch.arange(n)
    out = []
    for Rc in grid.split(chunk):
        R = Rc[:, None].expand(-1, len(tg), 3, 3)  # (m, T, 3, 3): every pose
        t = tg[None].expand(len(Rc), -1, 3)
        uv = project(transform_points(R, t, kp), K)  # (m, T, N, 2)
        u, v = uv[..., 0], uv[..., 1]
        inside = (u >= -0.5) & (u <= r - 0.5) & (v >= -0.5) & (v <= r - 0.5)
        u, v = u.clamp(0, r - 1), v.clamp(0, r - 1)
        u0, v0 = u.floor().clamp(max=r - 2).long(), v.floor().clamp(max=r - 2).long()
        a, b = u - u0, v - v0
        val = ((1 - a) * (1 - b) * H[ch, v0, u0] + a * (1 - b) * H[ch, v0, u0 + 1]
               + (1 - a) * b * H[ch, v0 + 1, u0] + a * b * H[ch, v0 + 1, u0 + 1])
        val = torch.where(inside, val, floor)
        out.append(torch.logsumexp(val.mean(-1), -1))  # coupled (Eq. 6), then the translations
    return torch.cat(out)


def coupled_by_hand(log_p: torch.Tensor) -> torch.Tensor:
    """Eq. 6 as a user would write it: the per-keypoint table (..., N) to the pose's log-likelihood (...)."""
    return log_p.mean(-1)


def callable_ratios(h, kp, K, grid, t_est) -> None:
    """A callable approximation against the built-in, eager and compiled, as speed ratios in one run."""
    def run(approx, compile_):
        return lambda: grid_log_likelihood(h, kp, grid, t_est, K, STEPS, EXTENT, approx=approx,
                                           compile=compile_)

    t0 = time.perf_counter()
    run(coupled_by_hand, True)()  # compiles the callable's stage (the built-in's stage 1 is compiled already)
    t_compile = time.perf_counter() - t0
    rb = Robust(0.1)
    ew = EntropyWeighted()
    t0 = time.perf_counter()
    run(rb, True)()
    t_compile_rb = time.perf_counter() - t0
    paths = [("built-in coupled, compiled", "coupled", True), ("built-in coupled, eager", "coupled", False),
             ("callable, compiled", coupled_by_hand, True), ("callable, eager", coupled_by_hand, False),
             ("robust (callable), compiled", rb, True), ("entropy weights (built-in), compiled", ew, True)]
    timed = {name: best_of(run(approx, c)) for name, approx, c in paths}
    base_w, base_c = timed["built-in coupled, compiled"][:2]
    print(f"\ncallable approximations ({torch.get_num_threads()} threads; first compiled call of the "
          f"callable {t_compile:.1f} s, of robust {t_compile_rb:.1f} s)")
    print(f"{'path':<38}{'wall':>9}{'cpu':>9}{'speed / built-in compiled':>27}{'(cpu)':>7}")
    for name, (w, c, _) in timed.items():
        print(f"{name:<38}{w * 1e3:>7.0f}ms{c * 1e3:>7.0f}ms{base_w / w:>27.2f}{base_c / c:>7.2f}")

    def gap(a, b):
        return float((normalise(timed[a][2]) - normalise(timed[b][2])).abs().max())

    diff = max(gap("callable, compiled", "built-in coupled, compiled"),
               gap("callable, eager", "built-in coupled, eager"))
    ratio = base_w / timed["callable, compiled"][0]
    print(f"callable vs built-in: max |d log density| {diff:.1e} (bar 1e-5); the callable compiled runs at "
          f"{ratio:.2f} x the built-in's compiled speed (bar 0.5)")
    if diff > 1e-5:
        raise SystemExit(f"FAILED: the callable differs from the built-in by {diff:.2e} > 1e-5")
    if ratio < 1 / 2:
        raise SystemExit(f"FAILED: the callable runs at {ratio:.2f} x the built-in's compiled speed (< 1/2)")


def best_of(f, repeat: int = 3) -> tuple[float, float, object]:
    """The best wall-clock and process CPU seconds of ``repeat`` calls, and the last result."""
    walls, cpus, res = [], [], None
    for _ in range(repeat):
        w, c = time.perf_counter(), time.process_time()
        res = f()
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    return min(walls), min(cpus), res


def normalise(ll: torch.Tensor) -> torch.Tensor:
    return ll.double() - torch.logsumexp(ll.double(), 0) + math.log(len(ll) / math.pi**2)


def peak_rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def reset_peak_rss() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")  # resets VmHWM to the current RSS (Linux >= 4.0)
        return True
    except OSError:
        return False


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="recursion 2, no recursion 5 (a smoke run)")
    args = ap.parse_args()
    s = 2 if args.quick else 3
    threads = torch.get_num_threads()
    print(f"torch {torch.__version__}, {threads} threads, OMP_WAIT_POLICY={os.environ['OMP_WAIT_POLICY']}, "
          f"{os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.1f} (the machine is shared: times vary)")
    h, kp, K, R_true, t_est = scene()
    grid = so3.healpix_grid(s)
    poses = len(grid) * STEPS**2
    print(f"setting: recursion {s} ({len(grid)} rotations) x {STEPS}x{STEPS} translations = "
          f"{poses / 1e6:.2f} M poses, N={N}, r={R_PX}")

    # naive: on every 8th rotation (its cost is linear in the poses), compared on those rotations
    sub = slice(None, None, 8)
    torch.set_num_threads(1)
    w_naive, c_naive, naive = best_of(lambda: naive_log_marginal(h, kp, K, grid[sub], t_est), repeat=1)
    torch.set_num_threads(threads)
    scale = len(grid) / len(grid[sub])
    w_naive, c_naive = w_naive * scale, c_naive * scale

    def err(ll):  # the same normalisation on the same rotations
        return float((normalise(ll[sub]) - normalise(naive)).abs().max())

    rows = [("naive broadcast", 1, w_naive, c_naive, 0.0)]

    def engine(compile_):
        return lambda: grid_log_likelihood(h, kp, grid, t_est, K, STEPS, EXTENT, compile=compile_)

    t0 = time.perf_counter()
    first = engine(True)()
    t_compile = time.perf_counter() - t0
    results = {}
    for compile_ in (False, True):
        for n_threads in sorted({threads, 1}, reverse=True):
            torch.set_num_threads(n_threads)
            w, c, results[compile_] = best_of(engine(compile_))
            name = f"engine {'compiled' if compile_ else 'eager'}"
            rows.append((name, n_threads, w, c, err(results[compile_])))
    torch.set_num_threads(threads)
    d_eager = float((results[True] - results[False]).abs().max())
    print(f"torch.compile: first call (compile + run) {t_compile:.1f} s; compiled vs eager max |d log L| "
          f"{d_eager:.1e}; first compiled result vs naive {err(first):.1e}")
    print("naive: timed on every 8th rotation with 1 thread, scaled to the whole grid")
    print(f"\n{'path':<17}{'threads':>8}{'wall':>9}{'cpu':>9}{'M poses/s':>11}{'x naive':>9}{'(cpu)':>7}"
          f"{'max|d log p|':>14}")
    for name, n_threads, w, c, e in rows:
        print(f"{name:<17}{n_threads:>8}{w * 1e3:>7.0f}ms{c * 1e3:>7.0f}ms{poses / w / 1e6:>11.1f}"
              f"{w_naive / w:>9.1f}{c_naive / c:>7.1f}{e:>14.1e}")
    print("(wall: best of 3; cpu: the process's CPU time, less sensitive to other jobs on the machine; "
          "x naive: ratio of wall times, (cpu): of CPU times)")
    worst = max(max(e for *_, e in rows), d_eager, err(first))
    if worst > 1e-4:
        raise SystemExit(f"FAILED: the engine differs from the naive reference by {worst:.2e} > 1e-4")
    callable_ratios(h, kp, K, grid, t_est)

    if args.quick:
        return
    # recursion 5: with the thread count that ran the compiled engine fastest above
    best = min((w, n) for name, n, w, c, e in rows if name == "engine compiled")[1]
    torch.set_num_threads(best)
    can_reset = reset_peak_rss()
    base = rss_mb()
    w, c, dense = best_of(lambda: rotation_distribution(h, kp, K, t_est, recursion=5), repeat=1)
    extra = peak_rss_mb() - base if can_reset else float("nan")
    grid5_mb = so3.grid_size(5) * 9 * 4 / 2**20
    print(f"\nrecursion 5 dense ({so3.grid_size(5) * STEPS**2 / 1e6:.0f} M poses, compiled, "
          f"{best} thread(s), the faster above): wall {w:.2f} s, cpu {c:.2f} s (grid built in the call); "
          f"peak extra memory {extra:.0f} MB (the cached float32 grid is {grid5_mb:.0f} MB of it)")
    w, c, dense = best_of(lambda: rotation_distribution(h, kp, K, t_est, recursion=5), repeat=1)
    print(f"recursion 5 dense again (grid cached): wall {w:.2f} s, cpu {c:.2f} s")
    truth = float(dense.log_likelihood(R_true))
    for keep in (None, 1024):
        def refine(keep=keep):
            return refined_rotation_distribution(h, kp, K, t_est, recursion=5, coarse_recursion=3, keep=keep)

        w, c, fine = best_of(refine, repeat=2)
        got = float(fine.log_likelihood(R_true))
        print(f"refined 3 -> 5 (keep {keep or 'default 4608'}): wall {w:.2f} s, cpu {c:.2f} s, "
              f"{len(fine)} cells; log-likelihood of the truth {got:.3f} vs dense {truth:.3f} "
              f"({got - truth:+.4f} nats; uniform {LOG_UNIFORM:.2f})")


if __name__ == "__main__":
    main()
