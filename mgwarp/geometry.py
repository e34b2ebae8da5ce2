"""Rigid-body maths shared by the tasks and the models: quaternions (x, y, z, w: Warp's and RLBench's order), rotation
matrices, yaw, Euler angles (the mount's zxy chain; the action space's extrinsic xyz) and oriented-box overlap.

NumPy only, importing nothing of mgwarp: the task layer (``mgwarp.tasks``, the lowest) and the models both import it.
"""

from __future__ import annotations

import math

import numpy as np

# ------------------------------------------------------------------------------------------------ quaternions


def quat_normalize(q) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError(f"quaternion: expected a non-zero finite (x, y, z, w), got {np.asarray(q).tolist()}")
    return q / n


def quat_mul(a, b) -> np.ndarray:
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def quat_conj(q) -> np.ndarray:
    return np.array([-q[0], -q[1], -q[2], q[3]], dtype=np.float64)


def quat_from_axis_angle(axis, angle: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    s = math.sin(angle * 0.5)
    return np.array([axis[0] * s, axis[1] * s, axis[2] * s, math.cos(angle * 0.5)])


def quat_to_matrix(q) -> np.ndarray:
    """Quaternions [..., 4] (x, y, z, w; normalised here) -> rotation matrices [..., 3, 3]."""
    q = np.asarray(q, np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.all(np.isfinite(n)) or np.any(n < 1e-9):
        raise ValueError(f"quaternion: expected a non-zero finite (x, y, z, w), got {q.tolist()}")
    x, y, z, w = np.moveaxis(q / n, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_to_quat(R, positive_w: bool = False) -> np.ndarray:
    """Rotation matrices [..., 3, 3] -> unit quaternions [..., 4] (x, y, z, w); ``positive_w``: the sign with w >= 0 (the
    action space's canonical one), else the sign Shepperd's method gives."""
    R = np.asarray(R, np.float64)
    m = R.reshape(-1, 3, 3)
    out = np.empty((m.shape[0], 4))
    for k, r in enumerate(m):
        tr = r[0, 0] + r[1, 1] + r[2, 2]
        if tr > 0:
            s = 2.0 * math.sqrt(tr + 1.0)
            q = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s]
        elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
            s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
            q = [0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s]
        elif r[1, 1] > r[2, 2]:
            s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
            q = [(r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s]
        else:
            s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
            q = [(r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s, (r[1, 0] - r[0, 1]) / s]
        q = np.asarray(q)
        q = q / np.linalg.norm(q)
        out[k] = -q if positive_w and q[3] < 0 else q
    return out.reshape(R.shape[:-2] + (4,))


def quat_slerp(a, b, t: float) -> np.ndarray:
    a, b = quat_normalize(a), quat_normalize(b)
    d = float(np.dot(a, b))
    if d < 0:
        b, d = -b, -d
    if d > 0.9995:
        return quat_normalize(a + t * (b - a))
    th = math.acos(min(1.0, d))
    return (math.sin((1 - t) * th) * a + math.sin(t * th) * b) / math.sin(th)


def quat_angle(a, b) -> float:
    """Rotation angle (radians) between two orientations."""
    d = abs(float(np.dot(quat_normalize(a), quat_normalize(b))))
    return 2.0 * math.acos(min(1.0, d))


# ------------------------------------------------------------------------------------------------ yaw


def yaw_quat(yaw: float) -> np.ndarray:
    return quat_from_axis_angle((0.0, 0.0, 1.0), yaw)


def yaw_matrix(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yawed_frame(origin, yaw: float):
    """A fixture's frame on the table: (origin [3], R [3,3], to_world(local xyz) -> world xyz)."""
    o = np.asarray(origin, np.float64)
    R = yaw_matrix(yaw)
    return o, R, lambda p: o + R @ np.asarray(p, np.float64)


# The gripper frame (RLBench's tip frame): z is the approach direction (palm -> fingertips), y the finger opening axis.
# "Pointing down" is a half turn about x: z -> -z, y -> -y.
Q_DOWN = np.array([1.0, 0.0, 0.0, 0.0])


def down_quat(yaw: float = 0.0) -> np.ndarray:
    """Gripper pointing straight down, fingers opening along the world direction (-sin(yaw), cos(yaw)) rotated by yaw."""
    return quat_mul(yaw_quat(yaw), Q_DOWN)


# ------------------------------------------------------------------------------------------------ Euler angles


def euler_zxy_to_matrix(a: float, b: float, c: float) -> np.ndarray:
    """Rz(a) @ Rx(b) @ Ry(c): the mount's three revolute axes, in chain order (world z, then x, then y)."""
    ca, sa, cb, sb, cc, sc = math.cos(a), math.sin(a), math.cos(b), math.sin(b), math.cos(c), math.sin(c)
    Rz = np.array([[ca, -sa, 0], [sa, ca, 0], [0, 0, 1]])
    Rx = np.array([[1, 0, 0], [0, cb, -sb], [0, sb, cb]])
    Ry = np.array([[cc, 0, sc], [0, 1, 0], [-sc, 0, cc]])
    return Rz @ Rx @ Ry


def matrix_to_euler_zxy(R, prefer_yaw: float | None = None) -> tuple[float, float, float]:
    """Inverse of :func:`euler_zxy_to_matrix`; yaw unwrapped towards ``prefer_yaw`` (so paths do not spin a full turn)."""
    R = np.asarray(R, dtype=np.float64)
    b = math.asin(max(-1.0, min(1.0, R[2, 1])))
    a = math.atan2(-R[0, 1], R[1, 1])
    c = math.atan2(-R[2, 0], R[2, 2])
    if prefer_yaw is not None:
        a += 2 * math.pi * round((prefer_yaw - a) / (2 * math.pi))
    return a, b, c


def matrix_to_euler_xyz(R: np.ndarray, lock_tol: float = 1e-9) -> np.ndarray:
    """Extrinsic xyz Euler angles (radians) of R = Rz(c) Ry(b) Rx(a); b in [-pi/2, pi/2], a and c in (-pi, pi].

    At the gimbal lock (b = +-90 deg) only a - c (b = +90) or a + c (b = -90) is defined. Where ``|cos b| <= lock_tol`` the
    angles are canonicalized as SciPy's ``as_euler('xyz')`` does: c = 0 and a carries the whole rotation left about the gripper axis.
    """
    R = np.asarray(R, np.float64)
    sb = np.clip(-R[..., 2, 0], -1.0, 1.0)
    b = np.arcsin(sb)
    regular = np.abs(np.cos(b)) > lock_tol
    # a of c = 0: the x angle of Ry(-b) R with b = +-90 exactly, i.e. atan2 of s R[0,1], s R[0,2] (s = sign b); at the lock
    # these are sin, cos of a - c (b = +90) or of a + c (b = -90); near it this is the x angle closest to R.
    a_lock = np.arctan2(np.sign(sb) * R[..., 0, 1], np.sign(sb) * R[..., 0, 2])
    a = np.where(regular, np.arctan2(R[..., 2, 1], R[..., 2, 2]), a_lock)
    c = np.where(regular, np.arctan2(R[..., 1, 0], R[..., 0, 0]), 0.0)
    return np.stack([a, b, c], -1)


def euler_xyz_to_matrix(e: np.ndarray) -> np.ndarray:
    """Extrinsic xyz Euler angles [..., 3] (radians) -> R = Rz(c) Ry(b) Rx(a) [..., 3, 3]."""
    e = np.asarray(e, np.float64)
    a, b, c = np.moveaxis(e, -1, 0)
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    return np.stack(
        [
            np.stack([cc * cb, cc * sb * sa - sc * ca, cc * sb * ca + sc * sa], -1),
            np.stack([sc * cb, sc * sb * sa + cc * ca, sc * sb * ca - cc * sa], -1),
            np.stack([-sb, cb * sa, cb * ca], -1),
        ],
        -2,
    )


# ------------------------------------------------------------------------------------------------ oriented box overlap


def obb_overlap(c1, R1, h1, c2, R2, h2, margin: float = 0.0) -> bool:
    """Separating-axis test for two oriented boxes (centre, rotation matrix with box axes as columns, half extents)."""
    c1, c2 = np.asarray(c1, float), np.asarray(c2, float)
    h1 = np.asarray(h1, float) + margin * 0.5
    h2 = np.asarray(h2, float) + margin * 0.5
    d = c2 - c1
    axes = [R1[:, i] for i in range(3)] + [R2[:, i] for i in range(3)]
    for i in range(3):
        for j in range(3):
            a = np.cross(R1[:, i], R2[:, j])
            n = np.linalg.norm(a)
            if n > 1e-6:
                axes.append(a / n)
    for ax in axes:
        r1 = float(np.sum(h1 * np.abs(R1.T @ ax)))
        r2 = float(np.sum(h2 * np.abs(R2.T @ ax)))
        if abs(float(d @ ax)) > r1 + r2:
            return False
    return True


__all__ = [
    "Q_DOWN",
    "down_quat",
    "euler_xyz_to_matrix",
    "euler_zxy_to_matrix",
    "matrix_to_euler_xyz",
    "matrix_to_euler_zxy",
    "matrix_to_quat",
    "obb_overlap",
    "quat_angle",
    "quat_conj",
    "quat_from_axis_angle",
    "quat_mul",
    "quat_normalize",
    "quat_slerp",
    "quat_to_matrix",
    "yaw_matrix",
    "yaw_quat",
    "yawed_frame",
]
