"""The camera rig, NumPy only: the cameras' names, their order in an observation, and their poses (world-to-camera
viewmat, OpenCV convention of :mod:`mgwarp.kernels.camera`, and pinhole K). Demo recording, the dataset, the observation
pipeline, evaluation and the config's checks all take these facts from here."""

from __future__ import annotations

import math

import numpy as np

from mgwarp.geometry import quat_to_matrix

FRONT = "front"
WRIST = "wrist"
EXTRA_CAMERAS = ("left_shoulder", "right_shoulder", WRIST)  # PerAct's other input cameras, optional
INPUT_CAMERAS = (FRONT, *EXTRA_CAMERAS)
MOVING_CAMERAS = (WRIST,)  # their pose follows the gripper: a viewmat per frame


def camera_order(names) -> list[str]:
    """The input cameras in their fixed order: front first (always), then the others as listed (duplicates dropped)."""
    out = [FRONT]
    for c in names:
        if c not in out:
            out.append(str(c))
    return out


def intrinsics_from_fov(fov_y_deg: float, width: int, height: int) -> np.ndarray:
    """Pinhole K for a vertical field of view, principal point at the image centre, square pixels."""
    if not (0.0 < fov_y_deg < 180.0):
        raise ValueError(f"fov_y_deg: expected a value in (0, 180) degrees, got {fov_y_deg}")
    if width < 1 or height < 1:
        raise ValueError(f"width/height: expected positive sizes, got {width}x{height}")
    f = 0.5 * height / math.tan(math.radians(fov_y_deg) * 0.5)
    return np.array([[f, 0.0, width * 0.5], [0.0, f, height * 0.5], [0.0, 0.0, 1.0]])


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """World-to-camera 4x4 (OpenCV) for a camera at ``eye`` looking at ``target``; ``up`` is world up."""
    eye = np.asarray(eye, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    up = np.asarray(up, dtype=np.float64)
    z = target - eye
    n = np.linalg.norm(z)
    if n == 0.0:
        raise ValueError("look_at: eye and target coincide")
    z /= n
    x = np.cross(z, up)  # camera x (right) = forward x up, since camera y points down
    if np.linalg.norm(x) < 1e-9:
        raise ValueError(f"look_at: view direction {z} is parallel to up {up}")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world coordinates
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ eye
    return T


# --------------------------------------------------------------------------------------------------- the camera rig
# RLBench-like front camera above the table's far edge, looking down at the workspace, and ManiGaussian's supervision
# views: the same height and horizontal distance, orbiting the vertical axis through the target, about -60..+55 degrees
# around the front view (GNFactor's layout). The front view itself is never a supervision view.
FRONT_EYE = (1.35, 0.0, 1.58)
RIG_TARGET = (0.2, 0.0, 0.8)
RIG_FOV_DEG = 40.0
ARC_DEGREES = (-60.0, 55.0)


def front_camera(image_size: int) -> tuple[np.ndarray, np.ndarray]:
    """(viewmat 4x4, K 3x3) of the front input camera."""
    return look_at(FRONT_EYE, RIG_TARGET), intrinsics_from_fov(RIG_FOV_DEG, image_size, image_size)


def supervision_cameras(count: int, image_size: int, arc=ARC_DEGREES) -> tuple[np.ndarray, np.ndarray]:
    """(viewmats [count,4,4], Ks [count,3,3]) spread evenly over ``arc`` degrees around the front view, skipping 0."""
    if count < 1:
        raise ValueError(f"count: expected at least one supervision camera, got {count}")
    eye = np.asarray(FRONT_EYE, dtype=np.float64)
    tgt = np.asarray(RIG_TARGET, dtype=np.float64)
    rel = eye[:2] - tgt[:2]
    radius, base = float(np.hypot(*rel)), float(np.arctan2(rel[1], rel[0]))
    # count + 1 evenly spaced angles with the one nearest the front view dropped, so no view duplicates the input.
    angles = np.linspace(arc[0], arc[1], count + 1)
    angles = np.delete(angles, int(np.argmin(np.abs(angles))))
    views = []
    for a in np.radians(angles):
        e = (tgt[0] + radius * np.cos(base + a), tgt[1] + radius * np.sin(base + a), eye[2])
        views.append(look_at(e, tgt))
    K = intrinsics_from_fov(RIG_FOV_DEG, image_size, image_size)
    return np.stack(views), np.repeat(K[None], count, 0)


LEFT_SHOULDER_EYE = (-0.2, 0.55, 1.5)
RIGHT_SHOULDER_EYE = (-0.2, -0.55, 1.5)
SHOULDER_TARGET = (0.25, 0.0, 0.8)
WRIST_FOV_DEG = 60.0


def extra_camera(name: str, image_size: int, tip_pose=None):
    """(viewmat, K) of the optional PerAct input cameras. The wrist camera rides on the gripper (needs ``tip_pose``)."""
    K = intrinsics_from_fov(RIG_FOV_DEG if name != WRIST else WRIST_FOV_DEG, image_size, image_size)
    if name == "left_shoulder":
        return look_at(LEFT_SHOULDER_EYE, SHOULDER_TARGET), K
    if name == "right_shoulder":
        return look_at(RIGHT_SHOULDER_EYE, SHOULDER_TARGET), K
    if name == WRIST:
        p = np.asarray(tip_pose[:3], np.float64)
        R = quat_to_matrix(tip_pose[3:])
        eye = p + R @ np.array([0.06, 0.0, -0.10])  # beside the palm, looking along the approach axis
        return look_at(eye, p + R @ np.array([0.0, 0.0, 0.15]), up=R @ np.array([1.0, 0.0, 0.0])), K
    raise ValueError(f"camera: expected one of front, {', '.join(EXTRA_CAMERAS)}, got {name!r}")


def input_camera(name: str, image_size: int, tip_pose=None):
    """(viewmat, K) of any input camera; a moving one at the gripper's ``tip_pose`` (a callable is called only then)."""
    if name == FRONT:
        return front_camera(image_size)
    if name in MOVING_CAMERAS and callable(tip_pose):
        tip_pose = tip_pose()
    return extra_camera(name, image_size, tip_pose)


__all__ = [
    "ARC_DEGREES",
    "EXTRA_CAMERAS",
    "FRONT",
    "FRONT_EYE",
    "INPUT_CAMERAS",
    "LEFT_SHOULDER_EYE",
    "MOVING_CAMERAS",
    "RIGHT_SHOULDER_EYE",
    "RIG_FOV_DEG",
    "RIG_TARGET",
    "SHOULDER_TARGET",
    "WRIST",
    "WRIST_FOV_DEG",
    "camera_order",
    "extra_camera",
    "front_camera",
    "input_camera",
    "intrinsics_from_fov",
    "look_at",
    "supervision_cameras",
]
