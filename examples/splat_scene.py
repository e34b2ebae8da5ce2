"""Splat a few coloured blobs of 3D Gaussians with mgwarp's Warp rasterizer.

What it shows: the renderer the Gaussian world model trains through (``mgwarp.splatting.rasterize``), called directly on
hand-made Gaussians and posed with the camera rig's front camera (``mgwarp.rig.front_camera``), the view every demo and
policy observation comes from. It writes the colour image and the depth map as PNGs and prints their paths and a few image
statistics.

Run it from the repository root:

    python examples/splat_scene.py                      # CPU, PNGs in a fresh temporary directory
    python examples/splat_scene.py --out out/ --size 256 --device cuda
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import torch

from mgwarp.splatting import rasterize
from mgwarp.rig import RIG_TARGET, front_camera
from mgwarp.viz import depth_to_rgb, save_png

# Three blobs on the workspace (the rig looks at RIG_TARGET, the middle of the table top): (centre xyz in metres, RGB).
BLOBS = [
    ((0.25, -0.18, 0.82), (0.95, 0.20, 0.15)),  # red, on the camera's left
    ((0.15, 0.00, 0.90), (0.20, 0.85, 0.25)),  # green, in the middle and a little higher
    ((0.30, 0.20, 0.80), (0.20, 0.35, 0.95)),  # blue, on the right
]


def make_gaussians(per_blob: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """``per_blob`` small Gaussians scattered (normal, 3 cm) around each blob's centre, jittered around its colour."""
    g = torch.Generator().manual_seed(seed)
    means, colors = [], []
    for centre, rgb in BLOBS:
        means.append(torch.tensor(centre) + 0.03 * torch.randn(per_blob, 3, generator=g))
        colors.append((torch.tensor(rgb) + 0.05 * torch.randn(per_blob, 3, generator=g)).clamp(0.0, 1.0))
    n = per_blob * len(BLOBS)
    quats = torch.randn(n, 4, generator=g)  # any orientation: w, x, y, z (the rasterizer normalizes them)
    scales = 0.008 + 0.012 * torch.rand(n, 3, generator=g)  # 8-20 mm per axis, linear (not log) scales
    opacities = torch.full((n,), 0.8)
    return {"means": torch.cat(means), "quats": quats, "scales": scales, "opacities": opacities, "colors": torch.cat(colors)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None, help="output directory (default: a new temporary directory)")
    ap.add_argument("--size", type=int, default=128, help="image width and height in pixels")
    ap.add_argument("--per-blob", type=int, default=300, help="Gaussians per blob")
    ap.add_argument("--device", default="cpu", help="torch device the Gaussians live on: cpu or cuda (Warp runs there too)")
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="mgwarp_splat_"))
    out.mkdir(parents=True, exist_ok=True)
    dev = torch.device(args.device)

    gs = {k: v.to(dev) for k, v in make_gaussians(args.per_blob).items()}
    # The front camera: a world-to-camera 4x4 (OpenCV convention: x right, y down, z forward) and a pinhole K for a
    # square image. rasterize takes C views at once: viewmats [C,4,4], Ks [C,3,3]; here C = 1.
    viewmat, K = front_camera(args.size)
    viewmats = torch.tensor(viewmat, dtype=torch.float32, device=dev)[None]
    Ks = torch.tensor(K, dtype=torch.float32, device=dev)[None]
    background = torch.full((1, 3), 0.1, device=dev)  # dark grey where no Gaussian is hit

    with torch.no_grad():  # rendering only; with gradients on, the result is differentiable w.r.t. every Gaussian parameter
        r = rasterize(
            gs["means"],
            gs["quats"],
            gs["scales"],
            gs["opacities"],
            colors=gs["colors"],
            viewmats=viewmats,
            Ks=Ks,
            width=args.size,
            height=args.size,
            background=background,
        )
    rgb = r.rgb[0].cpu().numpy()  # [H, W, 3] in [0, 1]
    depth = r.depth[0, ..., 0].cpu().numpy()  # [H, W] metres along the view axis (alpha-weighted)
    alpha = r.alpha[0, ..., 0].cpu().numpy()  # [H, W] accumulated opacity

    rgb_path = save_png(out / "splats_rgb.png", rgb)
    depth_path = save_png(out / "splats_depth.png", depth_to_rgb(np.where(alpha > 0.5, depth, 0.0)))
    print(f"gaussians: {len(gs['means'])} in {len(BLOBS)} blobs around {RIG_TARGET}, image {args.size}x{args.size}")
    print(f"rgb: {rgb_path}")
    print(f"depth: {depth_path}")
    covered = alpha > 0.5
    print(
        f"rgb mean {rgb.mean():.4f} std {rgb.std():.4f}; covered pixels {covered.mean():.1%}; "
        f"depth of covered pixels {depth[covered].min():.3f}..{depth[covered].max():.3f} m"
    )


if __name__ == "__main__":
    main()
