"""SE(3) augmentation applied consistently to the point cloud, the action labels and the supervision cameras.

One rigid world transform ``T`` per sample (PerAct/ManiGaussian's ranges): a yaw about the vertical axis through the action's
position (the official pivot, ``voxel/augmentation.py`` ``perturb_se3``), in ``yaw_step`` steps within ``+-yaw`` degrees, then a
translation uniform within ``+-translation`` times the bounds' extent per axis, so the action's position moves by the translation
alone. ``T`` is redrawn (up to ``tries`` times) until that position stays inside the bounds; if no draw does, the sample is left
unaugmented (identity).

Under ``T`` the scene moves, so everything that lives in world coordinates moves with it:

- points ``p -> R p + t`` (the front point cloud before voxelization);
- the action (the next keyframe's gripper pose, also the deformation predictor's input): position ``R x + t``, orientation
  ``R_T R_q``; the labels are re-discretized from it;
- every camera looking at the scene: world-to-camera ``V -> V T^-1``, so each pixel sees the same surface point as before.

The official code leaves the supervision cameras untransformed, so its render losses compare renders of a moved scene with images of
the unmoved one; here a render of transformed Gaussians from transformed cameras equals the untransformed render (tested).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from mgwarp.schema import AugmentConfig
from mgwarp.geometry import matrix_to_quat, quat_to_matrix, yaw_matrix
from mgwarp.kernels import upload
from mgwarp.models.actions import check_bounds, in_bounds


def sample_transform(rng: np.random.Generator, action_xyz, bounds, cfg: AugmentConfig) -> np.ndarray:
    """A random rigid transform [4, 4] (float64) that keeps ``action_xyz`` inside ``bounds``; identity if none of the tries does."""
    b = check_bounds(bounds)  # cfg's ranges were checked when the experiment loaded (mgwarp.config.validate)
    extent = b[3:] - b[:3]
    steps = int(math.floor(cfg.yaw / cfg.yaw_step + 1e-9))
    x = np.asarray(action_xyz, np.float64)
    for _ in range(cfg.tries):
        shift = rng.uniform(-1.0, 1.0, 3) * cfg.translation * extent
        yaw = math.radians(float(rng.integers(-steps, steps + 1)) * cfg.yaw_step)
        T = np.eye(4)
        T[:3, :3] = yaw_matrix(yaw)
        T[:3, 3] = x - T[:3, :3] @ x + shift  # the yaw pivots on the action's position
        if in_bounds(T[:3, :3] @ x + T[:3, 3], b):
            return T
    return np.eye(4)


def transform_points(points: torch.Tensor, T) -> torch.Tensor:
    """Points [..., 3] -> R p + t."""
    Tt = upload(np.asarray(T), points.device, points.dtype)  # no stream sync per sample
    return points @ Tt[:3, :3].T + Tt[:3, 3]


def transform_action(action: np.ndarray, T) -> np.ndarray:
    """RLBench action [9] (xyz, quat xyzw, open, ignore_collisions) under T; flags unchanged."""
    a = np.asarray(action, np.float64).copy()
    T = np.asarray(T, np.float64)
    a[:3] = T[:3, :3] @ a[:3] + T[:3, 3]
    a[3:7] = matrix_to_quat(T[:3, :3] @ quat_to_matrix(a[3:7]), positive_w=True)
    return a.astype(np.float32)


def transform_viewmat(viewmat, T):
    """World-to-camera matrices [..., 4, 4] of cameras moved with the scene: V T^-1 (numpy or torch)."""
    T = np.asarray(T, np.float64)
    Tinv = np.eye(4)
    Tinv[:3, :3] = T[:3, :3].T
    Tinv[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    if isinstance(viewmat, torch.Tensor):
        return viewmat @ torch.as_tensor(Tinv, dtype=viewmat.dtype, device=viewmat.device)
    return (np.asarray(viewmat, np.float64) @ Tinv).astype(np.asarray(viewmat).dtype)


def transform_quats_wxyz(quats: torch.Tensor, T) -> torch.Tensor:
    """Rotate Gaussian orientations [N, 4] (w, x, y, z) by T's rotation (left-multiplied quaternion)."""
    q = matrix_to_quat(np.asarray(T, np.float64)[:3, :3], positive_w=True)  # x, y, z, w
    r = torch.as_tensor([q[3], q[0], q[1], q[2]], dtype=quats.dtype, device=quats.device)
    w1, x1, y1, z1 = r
    w2, x2, y2, z2 = quats.unbind(-1)
    return torch.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        -1,
    )


__all__ = ["sample_transform", "transform_action", "transform_points", "transform_quats_wxyz", "transform_viewmat"]
