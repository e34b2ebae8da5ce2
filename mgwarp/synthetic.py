"""A synthetic RGB-D view of a tabletop (analytic ray casting, NumPy): the smallest real input for lifting and voxelization.

Used by ``mg quickstart`` before any physics exists and by tests that need a view with known geometry.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mgwarp.kernels.camera import PIXEL_CENTER, invert_rigid
from mgwarp.rig import front_camera

TABLE_Z = 0.752  # table top height (RLBench's)


@dataclass
class SyntheticView:
    rgb: np.ndarray  # [H, W, 3] float32 in [0, 1]
    depth: np.ndarray  # [H, W] float32 forward depth in metres, 0 where nothing is hit
    K: np.ndarray  # [3, 3]
    viewmat: np.ndarray  # [4, 4] world-to-camera (OpenCV)


# (centre, half extents, colour) of axis-aligned boxes standing on the table, and (centre, radius, colour) of spheres.
_BOXES = [
    ((0.15, -0.20, TABLE_Z + 0.04), (0.04, 0.04, 0.04), (0.9, 0.1, 0.1)),
    ((0.30, 0.15, TABLE_Z + 0.08), (0.06, 0.10, 0.08), (0.1, 0.3, 0.9)),
    ((-0.05, 0.05, TABLE_Z + 0.025), (0.05, 0.03, 0.025), (0.95, 0.85, 0.1)),
]
_SPHERES = [((0.05, -0.05, TABLE_Z + 0.05), 0.05, (0.1, 0.8, 0.2))]
_TABLE = ((-0.5, -0.7), (0.9, 0.7), (0.55, 0.42, 0.3))  # x/y extent and colour of the table top


def _ray_box(o, d, c, h):
    inv = 1.0 / np.where(np.abs(d) < 1e-12, 1e-12, d)
    t0 = (np.asarray(c) - np.asarray(h) - o) * inv
    t1 = (np.asarray(c) + np.asarray(h) - o) * inv
    tn = np.minimum(t0, t1).max(-1)
    tf = np.maximum(t0, t1).min(-1)
    return np.where((tf >= tn) & (tn > 0), tn, np.inf)


def _ray_sphere(o, d, c, r):
    oc = o - np.asarray(c)
    b = (oc * d).sum(-1)
    disc = b * b - ((oc * oc).sum(-1) - r * r)
    t = -b - np.sqrt(np.maximum(disc, 0.0))
    return np.where((disc >= 0) & (t > 0), t, np.inf)


def ray_cast(
    viewmat: np.ndarray, K: np.ndarray, size: int, boxes=(), spheres=(), table: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast axis-aligned ``boxes`` (centre, half extents, colour) and ``spheres`` (centre, radius, colour) standing on
    the table: (rgb float [H, W, 3] in [0, 1], forward depth float32 [H, W], 0 where nothing is hit)."""
    c2w = invert_rigid(viewmat)
    j: np.ndarray
    i: np.ndarray
    j, i = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    dirs_cam = np.stack(
        [(i + PIXEL_CENTER - K[0, 2]) / K[0, 0], (j + PIXEL_CENTER - K[1, 2]) / K[1, 1], np.ones_like(i, float)], -1
    )
    d = dirs_cam @ c2w[:3, :3].T  # not normalised: t along d is then the forward depth itself
    o = np.broadcast_to(c2w[:3, 3], d.shape)
    best = np.full(d.shape[:2], np.inf)
    color = np.zeros(d.shape, dtype=np.float64)

    def hit(t, col):
        nonlocal best
        closer = t < best
        best = np.where(closer, t, best)
        color[closer] = col

    if table:
        (x0, y0), (x1, y1), tcol = _TABLE
        t_table = np.where(d[..., 2] < 0, (TABLE_Z - o[..., 2]) / np.where(d[..., 2] < 0, d[..., 2], -1.0), np.inf)
        p = o + t_table[..., None] * d
        inside = (p[..., 0] >= x0) & (p[..., 0] <= x1) & (p[..., 1] >= y0) & (p[..., 1] <= y1)
        hit(np.where(inside & (t_table > 0), t_table, np.inf), tcol)
    for c, h, col in boxes:
        hit(_ray_box(o, d, c, h), col)
    if len(spheres):
        n = np.linalg.norm(d, axis=-1)  # a sphere needs a unit ray; its distance converts back to forward depth
        for c, r, col in spheres:
            hit(_ray_sphere(o, d / n[..., None], c, r) / n, col)
    depth = np.where(np.isfinite(best), best, 0.0).astype(np.float32)
    return np.clip(color, 0, 1) * (depth[..., None] > 0), depth


def render_view(image_size: int = 128) -> SyntheticView:
    """Ray-cast the fixed tabletop scene from the front camera of the standard rig."""
    viewmat, K = front_camera(image_size)
    rgb, depth = ray_cast(viewmat, K, image_size, _BOXES, _SPHERES)
    j = np.arange(image_size)[:, None, None]
    shade = 0.75 + 0.25 * (1.0 - j / image_size)  # a soft vertical gradient so flat colours show depth cues
    return SyntheticView(rgb=(rgb * shade).astype(np.float32), depth=depth, K=K, viewmat=viewmat)


__all__ = ["ray_cast", "render_view", "SyntheticView", "TABLE_Z"]
