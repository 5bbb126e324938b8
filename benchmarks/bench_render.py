"""Speed of the CPU renderer and the data path on this machine.

Run: ``.venv/bin/python benchmarks/bench_render.py [--repeats 20] [--images 20]``.

Prints, per object, the milliseconds per 128 x 128 frame of :func:`kipode.rendering.render` and of a
simple reference rasteriser (a Python loop over faces, each vectorised over its bounding box,
the textbook scheme), their ratio, and their agreement (share of pixels whose mask differs);
then the synthetic BOP writer's images per second at 640 x 480 and the crop dataset's items per
second, and the writer on ``--workers`` processes against one (the same images). The figures
depend on the load of the machine: other processes sharing the cores lower them.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np
import trimesh

from kipode.data.bop import BopDataset
from kipode.data.crops import CropDataset
from kipode.data.synthetic import default_render_workers, random_rotation, write_dataset
from kipode.keypoints import farthest_point_sampling
from kipode.objects import OBJECT_NAMES, make_object
from kipode.rendering import render

K128 = np.array([[220.0, 0, 63.5], [0, 220.0, 63.5], [0, 0, 1]])


def reference_mask_depth(mesh: trimesh.Trimesh, R, t, K, width: int, height: int):
    """The textbook z-buffer: loop over front faces, fill each one's bounding box (no shading)."""
    V = np.asarray(mesh.vertices) @ R.T + t
    depth = np.full((height, width), np.inf)
    for f in np.asarray(mesh.faces):
        P = V[f]
        if np.dot(np.cross(P[1] - P[0], P[2] - P[0]), P[0]) >= 0:
            continue
        uvw = P @ K.T
        x, y = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
        x0, x1 = max(int(np.ceil(x.min())), 0), min(int(np.floor(x.max())), width - 1)
        y0, y1 = max(int(np.ceil(y.min())), 0), min(int(np.floor(y.max())), height - 1)
        if x1 < x0 or y1 < y0:
            continue
        yy, xx = np.mgrid[y0:y1 + 1, x0:x1 + 1]
        area = (x[1] - x[0]) * (y[2] - y[0]) - (x[2] - x[0]) * (y[1] - y[0])
        if abs(area) < 1e-12:
            continue
        b1 = ((xx - x[0]) * (y[2] - y[0]) - (x[2] - x[0]) * (yy - y[0])) / area
        b2 = ((x[1] - x[0]) * (yy - y[0]) - (xx - x[0]) * (y[1] - y[0])) / area
        b0 = 1 - b1 - b2
        inside = (b0 >= -1e-9) & (b1 >= -1e-9) & (b2 >= -1e-9)
        z = 1.0 / (b0 / P[0, 2] + b1 / P[1, 2] + b2 / P[2, 2])
        sub = depth[y0:y1 + 1, x0:x1 + 1]
        closer = inside & (z < sub)
        sub[closer] = z[closer]
    mask = np.isfinite(depth)
    return mask, np.where(mask, depth, 0.0)


def _time(fn, repeats: int) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t0) / repeats


def bench_frames(repeats: int) -> None:
    rng = np.random.default_rng(0)
    print(f"{'object':>8} {'faces':>6} {'kipode ms':>10} {'reference ms':>13} {'speed-up':>9} "
          f"{'mask diff':>10}")
    meshes = [(n, make_object(n).mesh) for n in OBJECT_NAMES]
    meshes.append(("sphere", trimesh.creation.icosphere(subdivisions=4, radius=0.08)))
    for name, mesh in meshes:
        R, t = random_rotation(rng), np.array([0.0, 0.0, 0.5])
        ours = _time(lambda: render(mesh, R, t, K128, 128, 128), repeats)  # noqa: B023
        ref = _time(lambda: reference_mask_depth(mesh, R, t, K128, 128, 128), max(2, repeats // 10))  # noqa: B023
        m_ours = render(mesh, R, t, K128, 128, 128).mask
        m_ref, _ = reference_mask_depth(mesh, R, t, K128, 128, 128)
        diff = (m_ours != m_ref).sum() / max(m_ref.sum(), 1)
        print(f"{name:>8} {len(mesh.faces):>6} {ours * 1e3:>10.2f} {ref * 1e3:>13.1f} {ref / ours:>8.1f}x "
              f"{diff:>10.4f}")


def bench_parallel_writer(n_images: int, workers: int) -> None:
    """write_dataset with ``workers`` processes against one process, on the same images."""
    objects = [make_object(n) for n in OBJECT_NAMES]
    speed = {}
    for w in (1, workers):
        with tempfile.TemporaryDirectory() as root:
            info = write_dataset(root, objects, n_images=n_images, seed=0, progress=False, workers=w)
            speed[w] = info["images_per_second"]
            print(f"write_dataset, {w} worker(s): {speed[w]:.2f} images/s ({n_images} images, "
                  f"{info['seconds']:.1f} s, process start-up included)")
    print(f"  {workers} workers: {speed[workers] / speed[1]:.2f}x one process")


def bench_data(n_images: int) -> None:
    objects = [make_object(n) for n in OBJECT_NAMES]
    with tempfile.TemporaryDirectory() as root:
        info = write_dataset(root, objects, n_images=n_images, seed=0, progress=False)
        print(f"write_dataset 640 x 480, 1-3 objects + 0-2 occluders: {info['images_per_second']:.2f} "
              f"images/s, {info['bytes'] / n_images / 1e3:.0f} kB/image ({n_images} images, "
              f"{info['seconds']:.1f} s)")
        records = BopDataset(root, split="train")
        kp = {o.obj_id: farthest_point_sampling(o.mesh, 16, seed=0) for o in objects}
        for augment in (False, True):
            ds = CropDataset(records, kp, crop_size=64, augment=augment)
            n = min(len(ds), 60)
            t0 = time.perf_counter()
            for i in range(n):
                ds[i]
            dt = (time.perf_counter() - t0) / n
            print(f"CropDataset 64 px, augment={augment}: {1 / dt:.0f} items/s ({dt * 1e3:.1f} ms/item, "
                  "jpg decode included)")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--images", type=int, default=20)
    p.add_argument("--workers", type=int, default=default_render_workers(),
                   help="processes for the parallel writer (default: the CPU count, at most 8)")
    p.add_argument("--parallel-images", type=int, default=480,
                   help="images for the parallel-writer comparison (default: 480; below "
                        "kipode.data.synthetic.POOL_MIN_IMAGES the pool is not used)")
    args = p.parse_args()
    bench_frames(args.repeats)
    bench_data(args.images)
    if args.workers > 1:
        bench_parallel_writer(args.parallel_images, args.workers)


if __name__ == "__main__":
    main()
