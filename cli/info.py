"""``mg info`` (versions, devices, kernel cache) and ``mg quickstart`` (the README's main job)."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import guarded


def register(app: typer.Typer) -> None:
    app.command("info", help="Versions of mgwarp/warp/newton/torch, devices seen by Warp and torch, the Warp kernel cache.")(info)
    app.command("quickstart", help="Run the smallest end-to-end job that exists on built-in defaults and say where its outputs are.")(
        quickstart
    )


@guarded("info")
def info() -> None:
    import importlib.metadata as md

    import torch
    import warp as wp
    from rich.console import Console
    from rich.table import Table

    from mgwarp.kernels import _bridge

    _bridge.init()
    t = Table(title="mgwarp", show_header=False)
    for pkg in ("mgwarp", "warp-lang", "newton", "mujoco", "mujoco-warp", "torch", "numpy"):
        try:
            t.add_row(pkg, md.version(pkg))
        except md.PackageNotFoundError:
            t.add_row(pkg, "not installed")
    t.add_row("warp devices", ", ".join(f"{d.alias} ({d.name})" for d in wp.get_devices()))
    cuda = [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())] if torch.cuda.is_available() else []
    t.add_row("torch devices", ", ".join(["cpu"] + [f"cuda:{i} ({n})" for i, n in enumerate(cuda)]))
    t.add_row("warp kernel cache", str(wp.config.kernel_cache_dir))
    Console().print(t)


@guarded("quickstart")
def quickstart(
    out: Path = typer.Option(Path("runs/quickstart"), "--out", help="Directory for the pictures and the summary."),
    image_size: int = typer.Option(128, "--image-size", help="Side of the synthetic front view in pixels."),
    resolution: int = typer.Option(100, "--voxels", help="Voxels per side of the grid (the paper: 100)."),
) -> None:
    """At this stage: a synthetic front RGB-D view -> Warp lifting -> Warp voxelization -> a picture of the grid."""
    import torch

    from mgwarp.config import DataConfig
    from mgwarp.kernels import invert_rigid, lift_points
    from mgwarp.kernels.voxelize import voxelize
    from mgwarp.synthetic import render_view
    from mgwarp.viz import depth_to_rgb, save_png, tile, upscale, voxel_projections

    if image_size < 8:
        raise ValueError(f"--image-size: expected at least 8 pixels, got {image_size}")
    view = render_view(image_size)
    depth = torch.from_numpy(view.depth)[None]
    K = torch.from_numpy(view.K).float()[None]
    c2w = torch.from_numpy(invert_rigid(view.viewmat)).float()[None]
    lifted = lift_points(depth, K, c2w, rgb=torch.from_numpy(view.rgb)[None])
    bounds = DataConfig().bounds
    grid = voxelize(lifted.points, lifted.colors, bounds, resolution, valid=lifted.valid)[0].numpy()
    occupied = int(grid[9].sum())
    if occupied == 0:  # the synthetic scene lies inside the bounds: an empty grid means lifting or voxelization broke
        raise RuntimeError("quickstart: the voxel grid came out empty")
    h = 3 * image_size
    sheet = tile([upscale(view.rgb, h), upscale(depth_to_rgb(view.depth), h), upscale(voxel_projections(grid), h)])
    path = save_png(out / "voxels.png", sheet)
    print(f"front view {image_size}x{image_size}: {int(lifted.valid.sum())} valid points, {occupied} of {resolution}^3 voxels occupied")
    print(f"picture (rgb | depth | voxels top, front, side): {path}")
    print("next stages (generate-demos, train, eval) are not built yet; see `mg --help`")
