"""Lift + voxelize one 128x128 front RGB-D view into a 100^3 grid: Warp kernels against the torch reference (index_add;
what MGWARP_KERNELS=torch runs).

    python bench/voxelize.py [--device cpu|cuda] [--repeats 30] [--batch 1]

Prints median milliseconds per call for both and the ratio, measured in this one run.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from mgwarp.kernels import invert_rigid, lift_points
from mgwarp.kernels import upload
from mgwarp.kernels._torch_ref import lift_points_ref, voxelize_ref
from mgwarp.kernels.voxelize import voxelize
from mgwarp.synthetic import render_view

BOUNDS = [-0.3, -0.5, 0.6, 0.7, 0.5, 1.6]


def timed(fn, device, repeats, warmup=3):
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        if device == "cuda":
            a, b = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            a.record()
            fn()
            b.record()
            torch.cuda.synchronize()
            out.append(a.elapsed_time(b))
        else:
            t = time.perf_counter()
            fn()
            out.append((time.perf_counter() - t) * 1e3)
    return statistics.median(out)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--batch", type=int, default=1, help="views (samples) per call")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--voxels", type=int, default=100)
    a = ap.parse_args()
    dev = a.device
    v = render_view(a.size)
    B = a.batch
    depth = torch.from_numpy(v.depth)[None].repeat(B, 1, 1).to(dev)
    rgb = torch.from_numpy(v.rgb)[None].repeat(B, 1, 1, 1).to(dev)
    # K stays on the host, as the dataset yields it; both pipelines upload it without a stream sync
    K = torch.tensor(v.K, dtype=torch.float32)[None].repeat(B, 1, 1)
    c2w = torch.tensor(invert_rigid(v.viewmat), dtype=torch.float32)[None].repeat(B, 1, 1).to(dev)

    def ours():
        r = lift_points(depth, K, c2w, rgb=rgb)
        return voxelize(r.points, r.colors, BOUNDS, a.voxels, valid=r.valid)

    grid = torch.empty((B, 10) + (a.voxels,) * 3, device=dev)

    def ours_reuse():  # as a training loop calls it: one preallocated grid filled in place
        r = lift_points(depth, K, c2w, rgb=rgb)
        return voxelize(r.points, r.colors, BOUNDS, a.voxels, valid=r.valid, out=grid)

    def ref():
        p, c, ok = lift_points_ref(depth, upload(K, depth.device), c2w, rgb)
        return voxelize_ref(p, c, BOUNDS, a.voxels, valid=ok)

    # Lifting in float32 by two formulas can move a point across a voxel face by one ulp, so compare the grids on the
    # same lifted points, and count how many voxels the two whole pipelines place differently.
    r = lift_points(depth, K, c2w, rgb=rgb)
    err = float(
        (
            voxelize(r.points, r.colors, BOUNDS, a.voxels, valid=r.valid)
            - voxelize_ref(r.points, r.colors, BOUNDS, a.voxels, valid=r.valid)
        )
        .abs()
        .max()
    )
    moved = int((ours()[:, 9] != ref()[:, 9]).sum())
    t_ours = timed(ours, dev, a.repeats)
    t_reuse = timed(ours_reuse, dev, a.repeats)
    t_ref = timed(ref, dev, a.repeats)
    name = torch.cuda.get_device_name() if dev == "cuda" else f"cpu ({torch.get_num_threads()} torch threads)"
    print(f"lift+voxelize {B}x{a.size}^2 -> {a.voxels}^3 on {name}")
    print(f"grid max |ours - ref| on the same points = {err:.2e}; occupancy differing after both lifts: {moved} voxels")
    print(f"{'impl':<30}{'median ms':>10}{'speed-up':>10}")
    print(f"{'torch index_add (ref)':<30}{t_ref:>10.3f}{1.0:>9.2f}x")
    print(f"{'warp, new grid per call':<30}{t_ours:>10.3f}{t_ref / t_ours:>9.2f}x")
    print(f"{'warp, reused grid (out=)':<30}{t_reuse:>10.3f}{t_ref / t_reuse:>9.2f}x")


if __name__ == "__main__":
    main()
