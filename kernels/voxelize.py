"""Scatter-mean voxelization of coloured point clouds into PerAct/ManiGaussian's 10-channel grid (Warp kernels; their torch
reference under ``MGWARP_KERNELS=torch``, kernels/_backend.py)."""

from __future__ import annotations

import math

import torch

from . import _tensors
from ._backend import USE_WARP
from ._torch_ref import voxelize_ref

#: Output channels of :func:`voxelize`, in order.
CHANNELS = ("r", "g", "b", "x", "y", "z", "index_x", "index_y", "index_z", "occupancy")
NUM_CHANNELS = len(CHANNELS)


if USE_WARP:  # MGWARP_KERNELS=torch: no Warp, voxelize runs voxelize_ref
    import warp as wp

    from . import _bridge

    @wp.func
    def voxel_coord(p: float, lo: float, hi: float, res: int) -> int:
        """Voxel index of coordinate p along one axis, or -1 outside [lo, hi]; p == hi goes into the last voxel."""
        if not (p >= lo and p <= hi):  # also rejects NaN
            return -1
        k = int(wp.floor((p - lo) / (hi - lo) * float(res)))
        return wp.clamp(k, 0, res - 1)

    @wp.kernel
    def _scatter_kernel(
        points: wp.array2d(dtype=wp.vec3),
        colors: wp.array2d(dtype=wp.vec3),
        valid: wp.array2d(dtype=wp.bool),
        counts: wp.array(dtype=wp.int32),
        bounds: wp.array2d(dtype=wp.float32),
        res: int,
        grid: wp.array3d(dtype=wp.float32),
        owner: wp.array2d(dtype=wp.int32),
    ):
        b, n = wp.tid()
        owner[b, n] = -1
        if n >= counts[b] or not valid[b, n]:
            return
        p = points[b, n]
        ix = voxel_coord(p[0], bounds[b, 0], bounds[b, 3], res)
        iy = voxel_coord(p[1], bounds[b, 1], bounds[b, 4], res)
        iz = voxel_coord(p[2], bounds[b, 2], bounds[b, 5], res)
        if ix < 0 or iy < 0 or iz < 0:
            return
        v = (ix * res + iy) * res + iz
        c = colors[b, n]
        wp.atomic_add(grid, b, 0, v, c[0])
        wp.atomic_add(grid, b, 1, v, c[1])
        wp.atomic_add(grid, b, 2, v, c[2])
        wp.atomic_add(grid, b, 3, v, p[0])
        wp.atomic_add(grid, b, 4, v, p[1])
        wp.atomic_add(grid, b, 5, v, p[2])
        # The first point into a voxel owns it and turns its sums into means afterwards: O(N) work, not O(D^3).
        if wp.atomic_add(grid, b, 9, v, 1.0) == 0.0:
            owner[b, n] = v

    @wp.kernel
    def _mean_kernel(owner: wp.array2d(dtype=wp.int32), grid: wp.array3d(dtype=wp.float32)):
        b, n = wp.tid()
        v = owner[b, n]
        if v < 0:
            return
        inv = 1.0 / grid[b, 9, v]
        for ch in range(6):
            grid[b, ch, v] = grid[b, ch, v] * inv
        grid[b, 9, v] = 1.0

    @wp.kernel
    def _init_kernel(res: int, grid: wp.array3d(dtype=wp.float32)):
        """Every voxel: zero sums and occupancy, and PerAct's index channels (voxel index / D)."""
        b, v = wp.tid()
        ix = v // (res * res)
        iy = (v // res) % res
        iz = v % res
        inv = 1.0 / float(res)
        for ch in range(6):
            grid[b, ch, v] = 0.0
        grid[b, 6, v] = float(ix) * inv
        grid[b, 7, v] = float(iy) * inv
        grid[b, 8, v] = float(iz) * inv
        grid[b, 9, v] = 0.0

    _init_launch = _bridge.CachedLaunch(_init_kernel)
    _scatter_launch = _bridge.CachedLaunch(_scatter_kernel)
    _mean_launch = _bridge.CachedLaunch(_mean_kernel)


def _index_grid(res: int) -> torch.Tensor:
    """[3, D^3] voxel index / D (what _init_kernel writes on the GPU)."""
    ar = torch.arange(res, dtype=torch.float32) / res
    return torch.stack(torch.meshgrid(ar, ar, ar, indexing="ij")).reshape(3, -1)


# Per-call constants cached by value: validated bounds on their device, default counts and validity masks.
_const_cache: dict = {}


def _cached(key, make):
    t = _const_cache.get(key)
    if t is None:
        if len(_const_cache) > 256:
            _const_cache.clear()
        t = _const_cache[key] = make()
    return t


def check_bounds(bounds, batch: int, device) -> torch.Tensor:
    """Bounds (xmin, ymin, zmin, xmax, ymax, zmax) as [6] or [B,6] -> float32 [B,6]; min < max on every axis.

    Host values (a list or CPU tensor) are validated on the host and their device copy is cached: no transfer or
    sync per call. Device tensors are validated with one read-back."""
    on_device = isinstance(bounds, torch.Tensor) and bounds.device.type != "cpu"
    b = torch.as_tensor(bounds.detach().cpu() if on_device else bounds, dtype=torch.float32)
    if b.ndim == 1 and b.shape[0] == 6:
        b = b[None].expand(batch, 6)
    if b.ndim != 2 or b.shape[-1] != 6 or b.shape[0] != batch:
        raise ValueError(f"bounds: expected [6] or [{batch}, 6] (xmin, ymin, zmin, xmax, ymax, zmax), got {list(b.shape)}")
    vals = b.tolist()
    flat = [x for row in vals for x in row]
    if not all(math.isfinite(x) for x in flat):
        raise ValueError(f"bounds: expected finite values, got {vals}")
    if not all(r[k] < r[k + 3] for r in vals for k in range(3)):
        raise ValueError(f"bounds: expected min < max on every axis, got {vals}")
    if on_device:
        return bounds.detach().to(torch.float32).expand(batch, 6).contiguous()
    dev = torch.device(device)
    # clone: on CPU .to() would return the caller's own tensor, which they may change in place later
    return _cached(("bounds", tuple(flat), batch, dev), lambda: b.to(dev).contiguous().clone())


def voxelize(
    points: torch.Tensor,
    colors: torch.Tensor,
    bounds,
    resolution: int,
    counts: torch.Tensor | None = None,
    valid: torch.Tensor | None = None,
    out: torch.Tensor | None = None,
) -> torch.Tensor:
    """Voxelize point clouds into a [B, 10, D, D, D] grid, D = ``resolution``, axes ordered (x, y, z).

    ``points``/``colors`` are [B, N, 3] (or [N, 3] for one sample, giving B = 1). Sample b uses its first ``counts[b]`` points
    (all N by default) that are ``valid`` (all by default) and inside ``bounds`` (closed box; points on the max
    faces go into the last voxel, points outside are ignored). Channels (:data:`CHANNELS`): mean colour (3), mean
    world xyz (3), voxel index / D (3, on every voxel, as PerAct's index grid), occupancy (1). Empty voxels hold
    zeros except their index channels.

    ``out``: an optional preallocated float32 [B, 10, D, D, D] grid on the points' device to fill in place (a training
    loop reuses one buffer; on CPU a fresh 40 MB grid per call costs more in page faults than the whole scatter).
    """
    _tensors.check_float_tensor(points, "points", last_dims=(3,))
    _tensors.check_float_tensor(colors, "colors", last_dims=(3,))
    if points.ndim == 2:
        points, colors = points[None], colors[None]
        if valid is not None:
            valid = valid[None]
    if points.ndim != 3:
        raise ValueError(f"points: expected shape [B, N, 3] or [N, 3], got {list(points.shape)}")
    if tuple(colors.shape) != tuple(points.shape):
        raise ValueError(f"colors: expected shape {list(points.shape)} to match points, got {list(colors.shape)}")
    if not isinstance(resolution, int) or isinstance(resolution, bool) or resolution < 1:
        raise ValueError(f"resolution: expected an integer >= 1, got {resolution!r}")
    B, N, _ = points.shape
    dev = points.device
    b = check_bounds(bounds, B, dev)
    if counts is None:
        counts_t = _cached(("counts", B, N, dev), lambda: torch.full((B,), N, dtype=torch.int32, device=dev))
    else:
        counts_t = torch.as_tensor(counts)
        if counts_t.shape != (B,) or counts_t.is_floating_point():
            raise ValueError(
                f"counts: expected {B} integer point counts, got shape {list(counts_t.shape)} dtype {counts_t.dtype}"
            )
        host = counts_t.tolist()  # one read-back for device counts: the range check is worth it
        if any(c < 0 or c > N for c in host):
            raise ValueError(f"counts: expected values in [0, {N}], got {host}")
        counts_t = counts_t.to(dev, torch.int32).contiguous()
    if valid is None:
        valid_t = _cached(("valid", B, N, dev), lambda: torch.ones((B, N), dtype=torch.bool, device=dev))
    else:
        if tuple(valid.shape) != (B, N):
            raise ValueError(f"valid: expected shape [{B}, {N}], got {list(valid.shape)}")
        valid_t = valid.to(dev, torch.bool).contiguous()

    D = resolution
    shape = (B, NUM_CHANNELS, D, D, D)
    if out is not None and (
        tuple(out.shape) != shape or out.dtype != torch.float32 or out.device != dev or not out.is_contiguous()
    ):
        raise ValueError(
            f"out: expected a contiguous float32 tensor of shape {list(shape)} on {dev}, got {out.dtype} {list(out.shape)} on {out.device}"
        )
    if not USE_WARP:
        grid = voxelize_ref(points.to(torch.float32), colors.to(torch.float32), b, D, counts_t, valid_t)
        return grid if out is None else out.copy_(grid)
    if out is None:
        grid = torch.empty((B, NUM_CHANNELS, D * D * D), dtype=torch.float32, device=dev)
    else:
        grid = out.view(B, NUM_CHANNELS, D * D * D)
    ct = _bridge.to_ctype
    g = ct(grid)
    if dev.type == "cpu":  # memset + a copy of the cached index grid beat a serial CPU kernel over D^3 voxels
        grid.zero_()
        grid[:, 6:9] = _cached(("index", D, dev), lambda: _index_grid(D))
    else:  # one launch instead of two on the GPU
        _init_launch((B, D * D * D), [D, g], like=points)
    if N > 0:
        # Locals keep converted inputs alive until the launches are queued (descriptors hold no reference).
        pts = points.to(torch.float32).contiguous()
        cols = colors.to(torch.float32).contiguous()
        owner = torch.empty((B, N), dtype=torch.int32, device=dev)
        ow = ct(owner)
        _scatter_launch((B, N), [ct(pts, wp.vec3), ct(cols, wp.vec3), ct(valid_t), ct(counts_t), ct(b), D, g, ow], like=points)
        _mean_launch((B, N), [ow, g], like=points)
    return grid.view(shape)
