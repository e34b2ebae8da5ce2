"""Lift RGB-D images to world-space point clouds (Warp kernel, torch in and out; its torch reference under
``MGWARP_KERNELS=torch``, kernels/_backend.py)."""

from __future__ import annotations

from typing import NamedTuple

import torch

from . import _tensors
from ._backend import USE_WARP
from ._torch_ref import lift_points_ref
from .camera import check_intrinsics, check_pose


class LiftResult(NamedTuple):
    """Points per camera in pixel order (row-major): ``points[c, j*W + i]`` comes from pixel (i, j).

    Invalid pixels are *masked*, not dropped, so shapes stay fixed (no host sync on CUDA): their ``valid`` entry
    is False and their point and colour are zero.
    """

    points: torch.Tensor  # [C, H*W, 3] world coordinates, float32
    colors: torch.Tensor | None  # [C, H*W, 3] float32, or None without rgb
    valid: torch.Tensor  # [C, H*W] bool


if USE_WARP:  # MGWARP_KERNELS=torch: no Warp, lift_points runs lift_points_ref
    import warp as wp

    from . import _bridge
    from .camera import unproject_pixel

    @wp.kernel
    def _lift_kernel(
        depth: wp.array3d(dtype=wp.float32),
        rgb: wp.array3d(dtype=wp.vec3),
        Ks: wp.array(dtype=wp.mat33),
        cam_to_world: wp.array(dtype=wp.mat44),
        max_depth: float,
        has_rgb: int,
        points: wp.array2d(dtype=wp.vec3),
        colors: wp.array2d(dtype=wp.vec3),
        valid: wp.array2d(dtype=wp.bool),
    ):
        c, j, i = wp.tid()
        width = depth.shape[2]
        n = j * width + i
        z = depth[c, j, i]
        if not (z > 0.0 and z <= max_depth and z < 1.0e30):
            points[c, n] = wp.vec3(0.0)
            if has_rgb != 0:
                colors[c, n] = wp.vec3(0.0)
            valid[c, n] = False
            return
        K = Ks[c]
        pc = unproject_pixel(i, j, z, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
        T = cam_to_world[c]
        points[c, n] = wp.vec3(
            T[0, 0] * pc[0] + T[0, 1] * pc[1] + T[0, 2] * pc[2] + T[0, 3],
            T[1, 0] * pc[0] + T[1, 1] * pc[1] + T[1, 2] * pc[2] + T[1, 3],
            T[2, 0] * pc[0] + T[2, 1] * pc[1] + T[2, 2] * pc[2] + T[2, 3],
        )
        if has_rgb != 0:
            colors[c, n] = rgb[c, j, i]
        valid[c, n] = True

    _lift_launch = _bridge.CachedLaunch(_lift_kernel)


def lift_points(
    depth: torch.Tensor,
    K: torch.Tensor,
    cam_to_world: torch.Tensor,
    rgb: torch.Tensor | None = None,
    max_depth: float | None = None,
) -> LiftResult:
    """Back-project forward-depth images [C,H,W] (metres) through ``K`` [C,3,3] and ``cam_to_world`` [C,4,4].

    A pixel is invalid when its depth is <= 0, NaN, inf or beyond ``max_depth``. ``rgb`` [C,H,W,3] is carried
    along per point (any float range; ManiGaussian uses [-1, 1]). Conventions: ``mgwarp.kernels.camera``.

    ``K`` may live on the host (as a dataset yields it) with the images on a GPU: it is then checked on the host and
    uploaded without a stream sync. A device ``K`` costs one read-back (a sync) for its check.
    """
    _tensors.check_float_tensor(depth, "depth", ndim=3)
    C, H, W = depth.shape
    if C == 0 or H == 0 or W == 0:
        raise ValueError(f"depth: expected a non-empty [C, H, W] tensor, got {list(depth.shape)}")
    _tensors.check_float_tensor(K, "K")
    check_intrinsics(K)
    if K.shape[0] != C:
        raise ValueError(f"K: expected {C} cameras to match depth, got {K.shape[0]}")
    _tensors.check_float_tensor(cam_to_world, "cam_to_world")
    check_pose(cam_to_world, "cam_to_world", C)
    if rgb is not None:
        _tensors.check_float_tensor(rgb, "rgb")
        if tuple(rgb.shape) != (C, H, W, 3):
            raise ValueError(f"rgb: expected shape [{C}, {H}, {W}, 3] to match depth, got {list(rgb.shape)}")
    if max_depth is not None and not (max_depth > 0):
        raise ValueError(f"max_depth: expected a positive value or None, got {max_depth}")

    dev = depth.device
    f32 = torch.float32
    # Locals keep converted inputs alive until the launch is queued (descriptors hold no reference).
    depth_f = depth.to(f32).contiguous()
    rgb_f = rgb.to(dev, f32).contiguous() if rgb is not None else None
    K_f = _tensors.upload(K, dev)
    c2w_f = cam_to_world.to(dev, f32).contiguous()
    if not USE_WARP:
        return LiftResult(*lift_points_ref(depth_f, K_f, c2w_f, rgb_f, max_depth))
    ct = _bridge.to_ctype
    points = torch.empty((C, H * W, 3), dtype=f32, device=dev)
    valid = torch.empty((C, H * W), dtype=torch.bool, device=dev)
    colors = torch.empty((C, H * W, 3), dtype=f32, device=dev) if rgb is not None else None
    colors_arg = colors
    if rgb_f is None:  # never touched (has_rgb = 0), but the launch wants array descriptors
        rgb_f = torch.empty((0, 0, 0, 3), dtype=f32, device=dev)
        colors_arg = torch.empty((0, 0, 3), dtype=f32, device=dev)
    _lift_launch(
        (C, H, W),
        [
            ct(depth_f),
            ct(rgb_f, wp.vec3),
            ct(K_f, wp.mat33),
            ct(c2w_f, wp.mat44),
            float(max_depth) if max_depth is not None else float("inf"),
            int(rgb is not None),
            ct(points, wp.vec3),
            ct(colors_arg, wp.vec3),
            ct(valid),
        ],
        like=depth,
    )
    return LiftResult(points, colors, valid)
