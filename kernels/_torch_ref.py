"""Plain torch references of the Warp kernels, for tests and benchmarks (same contract, no Warp)."""

from __future__ import annotations

import torch

from .camera import PIXEL_CENTER


def lift_points_ref(depth, K, cam_to_world, rgb=None, max_depth=None):
    """Torch version of :func:`mgwarp.kernels.lifting.lift_points`."""
    C, H, W = depth.shape
    dev = depth.device
    j, i = torch.meshgrid(torch.arange(H, device=dev), torch.arange(W, device=dev), indexing="ij")
    u = (i.to(depth.dtype) + PIXEL_CENTER)[None]
    v = (j.to(depth.dtype) + PIXEL_CENTER)[None]
    z = depth
    fx, fy = K[:, 0, 0, None, None], K[:, 1, 1, None, None]
    cx, cy = K[:, 0, 2, None, None], K[:, 1, 2, None, None]
    pc = torch.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], -1).reshape(C, H * W, 3)
    pw = pc @ cam_to_world[:, :3, :3].transpose(1, 2) + cam_to_world[:, None, :3, 3]
    limit = float("inf") if max_depth is None else max_depth
    valid = ((z > 0) & (z <= limit) & torch.isfinite(z)).reshape(C, H * W)
    pw = torch.where(valid[..., None], pw, torch.zeros_like(pw))
    colors = None if rgb is None else rgb.reshape(C, H * W, 3) * valid[..., None]
    return pw, colors, valid


def voxelize_ref(points, colors, bounds, resolution, counts=None, valid=None):
    """Torch ``scatter_reduce`` version of :func:`mgwarp.kernels.voxelize.voxelize` (points [B, N, 3])."""
    B, N, _ = points.shape
    D = resolution
    dev = points.device
    b = torch.as_tensor(bounds, dtype=points.dtype, device=dev)
    if b.ndim == 1:
        b = b[None].expand(B, 6)
    lo, hi = b[:, None, :3], b[:, None, 3:]
    keep = ((points >= lo) & (points <= hi)).all(-1)
    if counts is not None:
        keep &= torch.arange(N, device=dev)[None] < torch.as_tensor(counts, device=dev)[:, None]
    if valid is not None:
        keep &= valid.bool()
    idx = torch.floor((points - lo) / (hi - lo) * D).long().clamp(0, D - 1)
    flat = (idx[..., 0] * D + idx[..., 1]) * D + idx[..., 2]
    flat = flat + torch.arange(B, device=dev)[:, None] * D**3
    feats = torch.cat([colors, points, torch.ones_like(points[..., :1])], -1)[keep]
    flat = flat[keep]
    sums = torch.zeros(B * D**3, 7, dtype=points.dtype, device=dev)
    sums.scatter_reduce_(0, flat[:, None].expand(-1, 7), feats, reduce="sum")
    count = sums[:, 6:]
    mean = torch.where(count > 0, sums[:, :6] / count.clamp(min=1), torch.zeros_like(sums[:, :6]))
    occ = (count > 0).to(points.dtype)
    ar = torch.arange(D, device=dev, dtype=points.dtype) / D
    gx, gy, gz = torch.meshgrid(ar, ar, ar, indexing="ij")
    index = torch.stack([gx, gy, gz]).reshape(1, 3, D**3).expand(B, 3, D**3)
    mean = mean.view(B, D**3, 6).transpose(1, 2)
    occ = occ.view(B, D**3, 1).transpose(1, 2)
    return torch.cat([mean, index, occ], 1).reshape(B, 10, D, D, D)
