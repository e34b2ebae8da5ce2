"""Cameras: the rig of mgwarp.rig rendered with ``newton.sensors.SensorCamera`` (RGB + forward depth).

Rays are built from each camera's K with pixel centres at +0.5 (the OpenCV convention of kernels/camera.py) and turned
into the sensor's OpenGL-style frame (looks along -Z, +Y up), so what is recorded matches K and the viewmat exactly.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import warp as wp

from mgwarp.kernels.camera import invert_rigid, opencv_to_opengl
from mgwarp.rig import front_camera, input_camera, supervision_cameras

from mgwarp.geometry import matrix_to_quat


class Renderer:
    """Renders any set of (viewmat, K) cameras of one model; all cameras share one image size."""

    def __init__(self, model, image_size: int):
        from newton.sensors import SensorCamera

        if image_size < 8:
            raise ValueError(f"image_size: expected at least 8 pixels, got {image_size}")
        self.model = model
        self.size = int(image_size)
        self.sensor = SensorCamera(model)
        self.sensor.create_default_light(enable_shadows=False, direction=wp.vec3(-0.45, 0.3, -0.84))
        self.sensor.set_ambient_light((0.35, 0.35, 0.38), (0.12, 0.12, 0.13))
        cfg = SensorCamera.RenderConfig()
        cfg.enable_shadows = False
        self.config = cfg
        self._rays: dict[tuple, Any] = {}
        self._buffers: dict[int, Any] = {}

    def _rays_for(self, K: np.ndarray):
        key = tuple(np.round(np.asarray(K, np.float64).ravel(), 6))
        if key not in self._rays:
            n = self.size
            u = np.arange(n) + 0.5
            uu: np.ndarray
            vv: np.ndarray
            uu, vv = np.meshgrid(u, u)  # [row, col]
            x = (uu - K[0, 2]) / K[0, 0]
            y = (vv - K[1, 2]) / K[1, 1]
            d = np.stack([x, -y, -np.ones_like(x)], -1)  # OpenGL camera frame
            d /= np.linalg.norm(d, axis=-1, keepdims=True)
            rays: np.ndarray = np.zeros((n, n, 1, 2, 3), np.float32)
            rays[:, :, 0, 1] = d
            self._rays[key] = wp.array(rays.reshape(n, n, 1, 2, 3), dtype=wp.vec3f, device=self.model.device)
        return self._rays[key]

    def _bufs(self, count: int):
        if count not in self._buffers:
            s = self.sensor
            self._buffers[count] = (
                s.allocate_image_color(count, self.size, self.size),
                s.allocate_image_depth_forward(count, self.size, self.size),
            )
        return self._buffers[count]

    def render(self, state, viewmats: np.ndarray, Ks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """RGB uint8 [C, H, W, 3] and forward depth float32 metres [C, H, W] (0 where nothing is hit)."""
        viewmats = np.asarray(viewmats, np.float64).reshape(-1, 4, 4)
        Ks = np.asarray(Ks, np.float64).reshape(-1, 3, 3)
        if len(Ks) != len(viewmats):
            raise ValueError(f"render: expected one K per viewmat, got {len(Ks)} and {len(viewmats)}")
        if not np.allclose(Ks, Ks[0]):
            raise ValueError("render: expected cameras sharing one K")
        C = len(viewmats)
        xforms = []
        for V in viewmats:
            T = opencv_to_opengl(invert_rigid(V))
            q = matrix_to_quat(T[:3, :3])
            xforms.append(wp.transformf(wp.vec3f(*T[:3, 3]), wp.quatf(*q)))
        transforms = wp.array(xforms, dtype=wp.transformf, device=self.model.device)
        color, depth = self._bufs(C)
        self.model.bvh_refit_shapes(state)
        world = wp.zeros(C, dtype=wp.int32, device=self.model.device)
        self.sensor.update(
            state,
            transforms,
            self._rays_for(Ks[0]),
            color_image=color,
            forward_depth_image=depth,
            world_indices=world,
            render_config=self.config,
        )
        rgba = color.numpy().view(np.uint8).reshape(C, self.size, self.size, 4)
        d = depth.numpy().astype(np.float32)
        d[~np.isfinite(d) | (d >= 100.0)] = 0.0
        return rgba[..., :3].copy(), d


def capture(renderer: Renderer, state, cameras, image_size: int, tip_pose) -> dict:
    """One observation of ``state``: {camera: (RGB uint8 [H, W, 3], forward depth float32 [H, W], K, viewmat)} for each
    input camera in ``cameras``, a moving one posed at ``tip_pose`` (a callable: called only for a moving camera). One
    render call per camera (the cameras of one call must share K). Demo recording and evaluation both observe through it."""
    out = {}
    for cam in cameras:
        V, K = input_camera(cam, image_size, tip_pose)
        rgb, depth = renderer.render(state, V, K)
        out[cam] = (rgb[0], depth[0], K, V)
    return out


def rig(image_size: int, views: int):
    """Front camera and ``views`` supervision cameras of the standard rig."""
    fv, fK = front_camera(image_size)
    if views > 0:
        sv, sK = supervision_cameras(views, image_size)
    else:
        sv, sK = np.zeros((0, 4, 4)), np.zeros((0, 3, 3))
    return (fv, fK), (sv, sK)
