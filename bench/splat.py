"""Splatting benchmark on the ManiGaussian workload (issue #3).

16,384 Gaussians in the 1 m workspace [-0.3,-0.5,0.6]-[0.7,0.5,1.6], 128x128, RGB from SH degree 1 + 3 semantic
feature channels + depth, C = 1 and C = 4 views; forward and forward+backward; median after warm-up (CUDA events on
GPU). CPU: ours against the dense torch reference. GPU: ours, gsplat 1.5.3 and gswarp 1.1.0 when importable.

    python bench/splat.py [--device cpu|cuda] [--reps N] [--ref-reps N] [--no-ref] [--gaussians N] [--size S]

--gaussians / --size shrink the workload (a smoke run on a CPU: ``--gaussians 512 --size 32``); tables quote the default.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time

import numpy as np
import torch

from mgwarp.kernels import rasterize as kr
from mgwarp.kernels._torch_ref import rasterize_ref
from mgwarp.rig import intrinsics_from_fov, look_at
from mgwarp.splatting import rasterize

N_GAUSS = 16384
SIZE = 128
LO = np.array([-0.3, -0.5, 0.6])
HI = np.array([0.7, 0.5, 1.6])


def scene(device, C, seed=0, n=N_GAUSS, size=SIZE):
    """Random Gaussians in the workspace, the ManiGaussian front camera and views orbiting the vertical axis."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(LO, dtype=torch.float32), torch.tensor(HI, dtype=torch.float32)
    means = lo + (hi - lo) * torch.rand(n, 3, generator=g)
    quats = torch.randn(n, 4, generator=g)
    scales = 0.005 + 0.025 * torch.rand(n, 3, generator=g)  # the regressor's range: exp, clamped <= 0.05, init ~0.02
    opac = torch.sigmoid(torch.randn(n, generator=g))
    sh = 0.3 * torch.randn(n, 4, 3, generator=g)
    feats = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
    centre = (LO + HI) / 2
    front = np.array([1.35, 0.0, 1.58])  # RLBench front camera, looking at the workspace centre
    rel = front - centre
    r, h = math.hypot(rel[0], rel[1]), rel[2]
    base = math.atan2(rel[1], rel[0])
    angles = [0.0] if C == 1 else list(np.linspace(-60.0, 55.0, C))
    vms = []
    for a in angles:
        t = base + math.radians(a)
        eye = centre + np.array([r * math.cos(t), r * math.sin(t), h])
        vms.append(look_at(eye, centre))
    viewmats = torch.tensor(np.stack(vms), dtype=torch.float32)
    Ks = torch.tensor(intrinsics_from_fov(45.0, size, size), dtype=torch.float32)[None].repeat(C, 1, 1)
    t = [means, quats, scales, opac, sh, feats, viewmats, Ks]
    return [x.to(device) for x in t]


def timer(device):
    if device.type == "cuda":

        def run(fn, reps, warm):
            for _ in range(warm):
                fn()
            torch.cuda.synchronize()
            ts = []
            for _ in range(reps):
                a, b = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
                a.record()
                fn()
                b.record()
                b.synchronize()
                ts.append(a.elapsed_time(b))
            return statistics.median(ts)

    else:

        def run(fn, reps, warm):
            for _ in range(warm):
                fn()
            ts = []
            for _ in range(reps):
                t0 = time.perf_counter()
                fn()
                ts.append((time.perf_counter() - t0) * 1e3)
            return statistics.median(ts)

    return run


def ours_fns(data, grads, size=SIZE):
    means, quats, scales, opac, sh, feats, viewmats, Ks = data
    leaves = [x.clone().requires_grad_(True) for x in (means, quats, scales, opac, sh, feats)]

    def fwd():
        with torch.no_grad():
            return rasterize(means, quats, scales, opac, sh=sh, features=feats, viewmats=viewmats, Ks=Ks, width=size, height=size)

    def fwd_bwd():
        for p in leaves:
            p.grad = None
        m, q, s, o, c, f = leaves
        out = rasterize(m, q, s, o, sh=c, features=f, viewmats=viewmats, Ks=Ks, width=size, height=size)
        torch.autograd.backward(list(out), list(grads))

    return fwd, fwd_bwd


def ref_fns(data, grads, size=SIZE):
    means, quats, scales, opac, sh, feats, viewmats, Ks = data
    leaves = [x.clone().requires_grad_(True) for x in (means, quats, scales, opac, sh, feats)]

    def fwd():
        with torch.no_grad():
            return rasterize_ref(
                means, quats, scales, opac, sh=sh, features=feats, viewmats=viewmats, Ks=Ks, width=size, height=size
            )

    def fwd_bwd():
        # One view at a time: views are independent, and the dense graph of one view already holds ~16 GB.
        m, q, s, o, c, f = leaves
        for v in range(viewmats.shape[0]):
            out = rasterize_ref(
                m, q, s, o, sh=c, features=f, viewmats=viewmats[v : v + 1], Ks=Ks[v : v + 1], width=size, height=size
            )
            torch.autograd.backward(list(out), [g_[v : v + 1] for g_ in grads])

    return fwd, fwd_bwd


def gsplat_fns(data, grads, size=SIZE):
    from gsplat import rasterization, spherical_harmonics

    means, quats, scales, opac, sh, feats, viewmats, Ks = data
    C = viewmats.shape[0]
    leaves = [x.clone().requires_grad_(True) for x in (means, quats, scales, opac, sh, feats)]
    g_all = torch.cat([grads[0], grads[1], grads[2]], -1)  # rgb | features | expected depth

    def render(m, q, s, o, c, f):
        campos = torch.linalg.inv(viewmats)[:, :3, 3]
        dirs = m[None] - campos[:, None]
        rgb = torch.clamp_min(spherical_harmonics(1, dirs, c[None].expand(C, -1, -1, -1)) + 0.5, 0.0)
        colors = torch.cat([rgb, f[None].expand(C, -1, -1)], -1)
        img, alpha, _ = rasterization(
            m, q, s, o, colors, viewmats, Ks, size, size, near_plane=0.1, far_plane=4.0, render_mode="RGB+ED"
        )
        return img, alpha

    def fwd():
        with torch.no_grad():
            return render(means, quats, scales, opac, sh, feats)

    def fwd_bwd():
        for p in leaves:
            p.grad = None
        img, alpha = render(*leaves)
        torch.autograd.backward([img, alpha], [g_all, grads[3]])

    return fwd, fwd_bwd


def gswarp_fns(data, grads, view, size=SIZE):
    """gswarp (INRIA API: RGB only, one view per call)."""
    from gswarp import GaussianRasterizationSettings, GaussianRasterizer

    means, quats, scales, opac, sh, feats, viewmats, Ks = data
    dev = means.device
    n, f = 0.1, 4.0
    K = Ks[view]
    tanx, tany = size / (2 * K[0, 0].item()), size / (2 * K[1, 1].item())
    P = torch.zeros(4, 4, device=dev)
    P[0, 0], P[1, 1] = 1 / tanx, 1 / tany
    P[3, 2], P[2, 2], P[2, 3] = 1.0, f / (f - n), -(f * n) / (f - n)
    wv = viewmats[view].T.contiguous()  # row-vector convention of the INRIA code
    full = (wv @ P.T).contiguous()
    campos = torch.linalg.inv(viewmats[view])[:3, 3].contiguous()
    settings = GaussianRasterizationSettings(
        image_height=size,
        image_width=size,
        tanfovx=tanx,
        tanfovy=tany,
        bg=torch.zeros(3, device=dev),
        scale_modifier=1.0,
        viewmatrix=wv,
        projmatrix=full,
        sh_degree=1,
        campos=campos,
        prefiltered=False,
        debug=False,
        auto_tune_verbose=False,
    )
    rast = GaussianRasterizer(settings)
    leaves = [x.clone().requires_grad_(True) for x in (means, quats, scales, opac, sh)]
    g_rgb = grads[0][view].permute(2, 0, 1).contiguous()

    def render(m, q, s, o, c):
        m2d = torch.zeros_like(m, requires_grad=True)
        out = rast(means3D=m, means2D=m2d, opacities=o[:, None], shs=c, scales=s, rotations=q)
        return out[0]

    def fwd():
        with torch.no_grad():
            return render(means, quats, scales, opac, sh)

    def fwd_bwd():
        for p in leaves:
            p.grad = None
        render(*leaves).backward(g_rgb)

    return fwd, fwd_bwd


def stage_breakdown(data, grads, run, reps, warm, size=SIZE):
    """Per-stage medians of our pipeline (ms), each stage launched eagerly on a plan: project, bin/sort, blend fwd,
    blend bwd, project bwd. With graphs the stages of one direction run as one replay, so their sum is an upper bound."""
    means, quats, scales, opac, sh, feats, viewmats, Ks = data
    C = viewmats.shape[0]
    geo = kr.make_geometry(C, means.shape[0], C, size, size, 0.1, 4.0)
    fp = kr.feature_width(3)
    plan = kr.Plan(geo, torch.float32, means.device, sh.shape[1], 1, fp, capture=False)
    plan.load(means, quats, scales, opac, sh, feats, None, viewmats, Ks)
    total = plan.forward()
    plan.backward(*grads)

    def stage(fn):
        def go():
            with kr._stream_scope(plan.current_stream()):
                fn()

        return go

    st = {
        "project": run(stage(plan.stage_project), reps, warm),
        "bin/sort": run(stage(plan.stage_bin), reps, warm),
        "blend fwd": run(stage(plan.stage_blend), reps, warm),
        "blend bwd": run(stage(plan.stage_blend_backward), reps, warm),
        "project bwd": run(stage(plan.stage_project_backward), reps, warm),
    }
    st["capacity"] = plan.capacity
    return st, total


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--reps", type=int, default=None, help="timed repetitions (default 50 on GPU, 5 on CPU)")
    ap.add_argument("--ref-reps", type=int, default=1, help="timed repetitions of the dense reference (CPU)")
    ap.add_argument("--no-ref", action="store_true", help="skip the dense reference")
    ap.add_argument("--views", default="1,4")
    ap.add_argument("--skip", default="", help="comma-separated baselines to leave out on GPU: gsplat,gswarp")
    ap.add_argument("--gaussians", type=int, default=N_GAUSS, help=f"Gaussians (default {N_GAUSS}, the workload)")
    ap.add_argument("--size", type=int, default=SIZE, help=f"image side in pixels (default {SIZE})")
    args = ap.parse_args(argv)
    device = torch.device(args.device)
    gpu = device.type == "cuda"
    reps = args.reps or (50 if gpu else 5)
    warm = 10 if gpu else 1
    run = timer(device)
    torch.manual_seed(0)
    name = torch.cuda.get_device_name(device) if gpu else f"CPU ({torch.get_num_threads()} torch threads)"
    n, size = args.gaussians, args.size
    if n < 1 or size < 1:
        ap.error(f"--gaussians/--size: expected positive values, got {n} / {size}")
    print(f"# bench/splat.py on {name}: N={n}, {size}x{size}, SH1 + 3 features + depth, median of {reps}")
    rows = []
    for C in [int(c) for c in args.views.split(",")]:
        data = scene(device, C, n=n, size=size)
        g = torch.Generator().manual_seed(1)
        grads = [torch.randn(C, size, size, k, generator=g).to(device) for k in (3, 3, 1, 1)]
        impls = [("ours (mgwarp)", lambda: ours_fns(data, grads, size), reps, warm)]
        if not gpu and not args.no_ref:
            impls.append(("dense torch ref", lambda: ref_fns(data, grads, size), args.ref_reps, 1))
        skip = set(filter(None, args.skip.split(",")))
        if gpu and "gsplat" not in skip:
            impls.append(("gsplat 1.5.3", lambda: gsplat_fns(data, grads, size), reps, warm))
        if gpu and "gswarp" not in skip:
            impls.append(
                ("gswarp 1.1.0 (RGB, per view)", lambda: [gswarp_fns(data, grads, v, size) for v in range(C)], reps, warm)
            )
        res = {}
        for label, make, r, w in impls:
            try:
                fns = make()
                if isinstance(fns, list):  # one call per view
                    fwd = lambda fns=fns: [f[0]() for f in fns]  # noqa: E731
                    fb = lambda fns=fns: [f[1]() for f in fns]  # noqa: E731
                else:
                    fwd, fb = fns
                tf = run(fwd, r, w)
                tb = run(fb, r, w)
                res[label] = (tf, tb)
                rows.append((C, label, tf, tb))
            except Exception as e:  # a missing or broken baseline is reported, not fatal
                print(f"  skip {label} (C={C}): {type(e).__name__}: {str(e).splitlines()[0][:160]}")
        st, total = stage_breakdown(data, grads, run, reps, warm, size)
        cap = st.pop("capacity")
        print(
            f"C={C}: {total} tile intersections (capacity {cap}); eager stages (ms): "
            + ", ".join(f"{k} {v:.3f}" for k, v in st.items())
        )
        if "dense torch ref" in res and "ours (mgwarp)" in res:
            o, d = res["ours (mgwarp)"], res["dense torch ref"]
            print(f"C={C}: speed-up over the dense reference: forward {d[0] / o[0]:.1f}x, forward+backward {d[1] / o[1]:.1f}x")
    print()
    print("| C | implementation | forward (ms) | forward+backward (ms) |")
    print("|---|---|---|---|")
    for C, label, tf, tb in rows:
        print(f"| {C} | {label} | {tf:.3f} | {tb:.3f} |")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
