"""The one place that defines mgwarp's camera conventions. Every other module imports from here.

Conventions (OpenCV):
- Camera frame: x right, y down, z forward (into the scene). Depth is *forward* depth, the camera-frame z.
- ``viewmat`` is the 4x4 world-to-camera transform: ``p_cam = R @ p_world + t``.
  ``cam_to_world`` is its inverse.
- ``K`` is the 3x3 pinhole intrinsics [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] in pixels.
- Pixel (i, j) = (column, row) covers [i, i+1) x [j, j+1); it is sampled at its centre (i + 0.5, j + 0.5).
  So a camera-frame point (x, y, z) lands at u = fx*x/z + cx, v = fy*y/z + cy, and pixel (i, j) lifts from
  u = i + 0.5, v = j + 0.5.
- Images are stored row-major [H, W] (row j, column i).

Newton's ``SensorCamera`` (like OpenGL) looks along its local -Z with +Y up; ``opencv_to_opengl`` converts.
"""

from __future__ import annotations


import numpy as np
import torch

from ._backend import USE_WARP

PIXEL_CENTER = 0.5

# Rotates an OpenCV camera frame into an OpenGL one (flip y and z); it is its own inverse.
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])

if USE_WARP:  # MGWARP_KERNELS=torch: no Warp (kernels/_backend.py)
    import warp as wp

    @wp.func
    def unproject_pixel(i: int, j: int, z: float, fx: float, fy: float, cx: float, cy: float):
        """Camera-frame point seen at pixel (i, j) with forward depth z."""
        u = float(i) + PIXEL_CENTER
        v = float(j) + PIXEL_CENTER
        return wp.vec3((u - cx) / fx * z, (v - cy) / fy * z, z)


def invert_rigid(T):
    """Inverse of rigid 4x4 transforms [..., 4, 4] (numpy or torch)."""
    if isinstance(T, torch.Tensor):
        R = T[..., :3, :3]
        t = T[..., :3, 3:]
        out = torch.zeros_like(T)
        out[..., :3, :3] = R.transpose(-1, -2)
        out[..., :3, 3:] = -R.transpose(-1, -2) @ t
        out[..., 3, 3] = 1.0
        return out
    T = np.asarray(T)
    out = np.zeros_like(T)
    R = T[..., :3, :3]
    out[..., :3, :3] = np.swapaxes(R, -1, -2)
    out[..., :3, 3] = -np.einsum("...ji,...j->...i", R, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def opencv_to_opengl(cam_to_world: np.ndarray) -> np.ndarray:
    """Camera-to-world pose of an OpenCV camera expressed for an OpenGL-style camera (looks along local -Z)."""
    return np.asarray(cam_to_world) @ _CV_TO_GL


def project(points: torch.Tensor, viewmat: torch.Tensor, K: torch.Tensor):
    """World points [..., N, 3] -> pixel coordinates [..., N, 2] and forward depth [..., N] (torch reference)."""
    p = points @ viewmat[..., :3, :3].transpose(-1, -2) + viewmat[..., None, :3, 3]
    z = p[..., 2]
    u = K[..., None, 0, 0] * p[..., 0] / z + K[..., None, 0, 2]
    v = K[..., None, 1, 1] * p[..., 1] / z + K[..., None, 1, 2]
    return torch.stack([u, v], -1), z


def check_intrinsics(K: torch.Tensor, name: str = "K") -> None:
    """Raise ValueError unless K is [C,3,3] with non-zero finite focal lengths.

    Checked on the host: a device K costs one tiny copy, cheaper than a chain of device ops and their sync."""
    if K.ndim != 3 or tuple(K.shape[1:]) != (3, 3):
        raise ValueError(f"{name}: expected shape [C, 3, 3], got {list(K.shape)}")
    f = K.detach().to("cpu", torch.float64).numpy()[:, (0, 1), (0, 1)]
    bad = (f == 0) | ~np.isfinite(f)
    if bad.any():
        c = int(np.nonzero(bad.any(-1))[0][0])
        raise ValueError(f"{name}: expected non-zero finite focal lengths, got fx={f[c, 0]}, fy={f[c, 1]} for camera {c}")


def check_pose(T: torch.Tensor, name: str, count: int | None = None) -> None:
    """Raise ValueError unless T is [C,4,4] (C == count when given)."""
    if T.ndim != 3 or tuple(T.shape[1:]) != (4, 4):
        raise ValueError(f"{name}: expected shape [C, 4, 4], got {list(T.shape)}")
    if count is not None and T.shape[0] != count:
        raise ValueError(f"{name}: expected {count} cameras, got {T.shape[0]}")
