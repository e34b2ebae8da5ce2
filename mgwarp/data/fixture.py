"""A TEST FIXTURE, not demonstration data: tiny synthetic episodes in the real HDF5 format, for tests and benchmarks before (or
without) Newton demos.

A table with two boxes and a "gripper" sphere that moves between keyframes (so consecutive keyframes look different and L_dyna has
something to learn); every frame is ray-cast (NumPy) from the front camera and from ``views`` supervision cameras of the standard rig.
Episode k of a task gets its own path; actions are the sphere's pose at each keyframe.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mgwarp import synthetic
from mgwarp.rig import FRONT, front_camera, supervision_cameras

from .episode import CameraStream, Episode, write_episode
from .store import episode_path

TABLE_Z = synthetic.TABLE_Z
_BOXES = [
    ((0.15, -0.20, TABLE_Z + 0.04), (0.04, 0.04, 0.04), (0.9, 0.1, 0.1)),
    ((0.30, 0.15, TABLE_Z + 0.06), (0.05, 0.08, 0.06), (0.1, 0.3, 0.9)),
]
_SPHERE_R, _SPHERE_COL = 0.045, (0.95, 0.85, 0.1)


def ray_cast(viewmat: np.ndarray, K: np.ndarray, size: int, sphere_centre) -> tuple[np.ndarray, np.ndarray]:
    """(rgb uint8 [H,W,3], forward depth float32 [H,W]) of the fixture scene: two boxes and the moving "gripper" sphere."""
    rgb, depth = synthetic.ray_cast(viewmat, K, size, _BOXES, [(sphere_centre, _SPHERE_R, _SPHERE_COL)])
    return (rgb * 255).round().astype(np.uint8), depth


def make_episode(
    task: str, index: int, image_size: int = 32, views: int = 3, frames: int = 12, instruction: str | None = None
) -> Episode:
    rng = np.random.default_rng([index, len(task)])
    way = np.array([[0.0, 0.0, 1.1], [0.1 + 0.1 * rng.random(), -0.2, 0.9], [0.35, 0.2 * rng.random(), 1.0]])
    kf = np.array([frames // 2 - 1, frames - 1])
    pos = np.concatenate([np.linspace(way[0], way[1], kf[0] + 1), np.linspace(way[1], way[2], frames - kf[0])[1:]])
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (frames, 1))  # x, y, z, w: gripper pointing down (180 degrees about x)
    opened: np.ndarray = np.ones(frames, np.float32)
    opened[kf[0] + 1 :] = 0.0
    fv, fK = front_camera(image_size)
    sv, sK = supervision_cameras(views, image_size)
    front = [ray_cast(fv, fK, image_size, p) for p in pos]
    vimg = [[ray_cast(sv[v], sK[v], image_size, p) for v in range(views)] for p in pos]
    actions = np.concatenate([pos[kf], quat[kf], opened[kf, None], np.zeros((2, 1))], 1)
    J = 9
    return Episode(
        task=task,
        variation=0,
        instruction=instruction or f"{task.replace('_', ' ')} {index}",
        seed=index,
        split="train",
        success=True,
        dt=0.05,
        gripper_pose=np.concatenate([pos, quat], 1).astype(np.float32),
        gripper_open=opened,
        finger_positions=np.tile(opened[:, None] * 0.04, (1, 2)).astype(np.float32),
        joint_positions=np.zeros((frames, J), np.float32),
        joint_velocities=np.zeros((frames, J), np.float32),
        ignore_collisions=np.zeros(frames, np.float32),
        keyframes=kf,
        actions=actions.astype(np.float32),
        cameras={
            FRONT: CameraStream(
                np.stack([f[0] for f in front]), np.stack([f[1] for f in front]), fK.astype(np.float32), fv.astype(np.float32)
            )
        },
        view_frames=np.arange(frames),
        view_rgb=np.stack([[x[0] for x in row] for row in vimg]),
        view_depth=np.stack([[x[1] for x in row] for row in vimg]),
        view_K=sK.astype(np.float32),
        view_viewmat=sv.astype(np.float32),
    )


def write_fixture_demos(root: str | Path, tasks: list[str], episodes: int = 1, **kw) -> list[Path]:
    """Write ``<root>/train/<task>/episode_XXXX.h5`` fixture episodes; returns their paths."""
    out = []
    for t in tasks:
        for k in range(episodes):
            out.append(write_episode(episode_path(root, "train", t, k), make_episode(t, k, **kw)))
    return out


__all__ = ["make_episode", "ray_cast", "TABLE_Z", "write_fixture_demos"]
