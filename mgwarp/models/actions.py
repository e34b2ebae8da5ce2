"""The policy's action space: PerAct/ManiGaussian's discretization of an RLBench action and its inverse.

An RLBench action is ``[x, y, z, qx, qy, qz, qw, open, ignore_collisions]`` (quaternion x, y, z, w). Its labels:

- translation: the voxel of ``(x, y, z)`` in the D^3 grid over ``bounds``, as one class ``(ix * D + iy) * D + iz`` (the grid's
  (x, y, z) axis order, as :func:`mgwarp.kernels.voxelize.voxelize` lays it out);
- rotation: the quaternion made ``w >= 0``, converted to extrinsic xyz Euler angles in degrees (``R = Rz(c) Ry(b) Rx(a)``, as
  SciPy's ``as_euler('xyz')``, c = 0 at the gimbal lock), shifted by +180 and rounded to the nearest of ``360 / resolution``
  bins per axis (72 for 5 degrees; PerAct's ``np.around``);
- gripper open (2 classes) and ignore collisions (2 classes).

Back (:func:`decode_action`): the argmax voxel's centre, the bins' angles ``bin * resolution - 180`` (PerAct's inverse) converted to
a quaternion, and the two flags.
"""

from __future__ import annotations

from dataclasses import dataclass

import math

import numpy as np
import torch

from mgwarp.geometry import euler_xyz_to_matrix, matrix_to_euler_xyz, matrix_to_quat, quat_to_matrix

# ------------------------------------------------------------------------------------------------------------ labels


def rotation_bins(resolution: float) -> int:
    bins = 360.0 / resolution
    if resolution <= 0 or abs(bins - round(bins)) > 1e-9:
        raise ValueError(f"model.rotation_resolution: expected a divisor of 360 degrees, got {resolution}")
    return int(round(bins))


def check_bounds(bounds) -> np.ndarray:
    b = np.asarray(bounds, np.float64)
    if b.shape != (6,) or not np.all(b[:3] < b[3:]):
        raise ValueError(
            f"bounds: expected [xmin, ymin, zmin, xmax, ymax, zmax] with min < max, got {np.asarray(bounds).tolist()}"
        )
    return b


def point_to_voxel(xyz: np.ndarray, bounds, resolution: int) -> np.ndarray:
    """World points [..., 3] -> integer voxel indices [..., 3] in [0, D) (clamped: callers keep actions inside the bounds)."""
    b = check_bounds(bounds)
    idx = np.floor((np.asarray(xyz, np.float64) - b[:3]) / (b[3:] - b[:3]) * resolution).astype(np.int64)
    return np.clip(idx, 0, resolution - 1)


def voxel_center(index: np.ndarray, bounds, resolution: int) -> np.ndarray:
    b = check_bounds(bounds)
    return b[:3] + (np.asarray(index, np.float64) + 0.5) * (b[3:] - b[:3]) / resolution


def in_bounds(xyz, bounds) -> bool:
    b = check_bounds(bounds)
    p = np.asarray(xyz, np.float64)
    return bool(np.all(p >= b[:3]) and np.all(p <= b[3:]))


def quat_to_discrete_euler(quat_xyzw: np.ndarray, resolution: float) -> np.ndarray:
    """Unit quaternion (x, y, z, w) -> three Euler bin indices in [0, 360/resolution).

    As PerAct and the official code: degrees + 180 rounded to the *nearest* bin (``np.around``), bin 360/res wrapping to 0, so
    a pose at a bin centre keeps one label under float and physics noise (flooring split 0 degrees between bins 0 and 71).
    Poses whose y angle rounds to the +-90 deg bin are canonicalized at the gimbal lock (c = 0, see
    :func:`matrix_to_euler_xyz`): there a and c are not separately defined, and independent per-head argmaxes of two
    decompositions 180 deg apart would decode a 180 deg yaw error.
    """
    q = np.asarray(quat_xyzw, np.float64)
    q = q / np.linalg.norm(q)
    if q[3] < 0:
        q = -q
    n = rotation_bins(resolution)
    # The y bin is +-90 deg exactly when |b| >= 90 - res/2, i.e. |cos b| <= sin(res/2).
    lock_tol = math.sin(math.radians(resolution / 2))
    deg = np.degrees(matrix_to_euler_xyz(quat_to_matrix(q), lock_tol)) + 180.0
    return np.around(deg / resolution).astype(np.int64) % n


def discrete_euler_to_quat(bins: np.ndarray, resolution: float) -> np.ndarray:
    deg = np.asarray(bins, np.float64) * resolution - 180.0
    return matrix_to_quat(euler_xyz_to_matrix(np.radians(deg)), positive_w=True)


def encode_action(action: np.ndarray, bounds, voxel_size: int, rotation_resolution: float) -> dict[str, np.ndarray]:
    """An RLBench action [9] -> labels: trans (class in D^3), trans_index [3], trans_offset [3] (float, voxels from the
    voxel's centre), rot [3], grip, collide."""
    a = np.asarray(action, np.float64)
    if a.shape != (9,):
        raise ValueError(f"action: expected [x, y, z, qx, qy, qz, qw, open, ignore_collisions] (9 values), got shape {a.shape}")
    idx = point_to_voxel(a[:3], bounds, voxel_size)
    b = check_bounds(bounds)
    cell = (a[:3] - b[:3]) / (b[3:] - b[:3]) * voxel_size  # the point in voxel units
    return {
        "trans": np.int64((idx[0] * voxel_size + idx[1]) * voxel_size + idx[2]),
        "trans_index": idx,
        # where in its voxel the point lies, in voxels from the centre ([-0.5, 0.5]; the model.translation_offset head's label)
        "trans_offset": np.clip(cell - (idx + 0.5), -0.5, 0.5).astype(np.float32),
        "rot": quat_to_discrete_euler(a[3:7], rotation_resolution),
        "grip": np.int64(a[7] > 0.5),
        "collide": np.int64(a[8] > 0.5),
    }


def decode_action(
    trans_logits: torch.Tensor,
    rot_grip_logits: torch.Tensor,
    collide_logits: torch.Tensor,
    bounds,
    rotation_resolution: float,
    trans_offset: torch.Tensor | None = None,
) -> np.ndarray:
    """Logits of one sample (trans [D^3], rot+grip [3*bins + 2], collide [2]) -> RLBench action [9]. ``trans_offset`` [3, D^3]
    (a model.translation_offset head's output, voxels from each centre): the translation is the argmax voxel's centre moved
    by its offset; without it, the centre (PerAct's decoding)."""
    D = round(trans_logits.numel() ** (1 / 3))
    if D**3 != trans_logits.numel():
        raise ValueError(f"trans_logits: expected D^3 values, got {trans_logits.numel()}")
    n = rotation_bins(rotation_resolution)
    if rot_grip_logits.numel() != 3 * n + 2:
        raise ValueError(f"rot_grip_logits: expected {3 * n + 2} values, got {rot_grip_logits.numel()}")
    k = int(trans_logits.reshape(-1).argmax())
    idx = np.array([k // (D * D), (k // D) % D, k % D])
    xyz = voxel_center(idx, bounds, D)
    if trans_offset is not None:
        if trans_offset.shape != (3, D**3):
            raise ValueError(f"trans_offset: expected [3, {D**3}], got {list(trans_offset.shape)}")
        b = check_bounds(bounds)
        xyz = xyz + np.clip(trans_offset[:, k].detach().double().cpu().numpy(), -0.5, 0.5) * (b[3:] - b[:3]) / D
    rg = rot_grip_logits.reshape(-1).detach().float().cpu()
    bins = np.array([int(rg[i * n : (i + 1) * n].argmax()) for i in range(3)])
    quat = discrete_euler_to_quat(bins, rotation_resolution)
    grip = float(rg[3 * n :].argmax())
    collide = float(collide_logits.reshape(-1).argmax())
    return np.concatenate([xyz, quat, [grip, collide]]).astype(np.float32)


def predicted_action(out: dict, bounds, rotation_resolution: float, sample: int = 0) -> np.ndarray:
    """The RLBench action [9] the agent's logits ``out`` (trans, rot, grip, collide and, with model.translation_offset,
    trans_offset; a batch) choose for ``sample``."""
    rot_grip = torch.cat([out["rot"][sample].reshape(-1), out["grip"][sample]])
    offset = out["trans_offset"][sample] if "trans_offset" in out else None
    return decode_action(out["trans"][sample], rot_grip, out["collide"][sample], bounds, rotation_resolution, offset)


@dataclass(frozen=True)
class ActionSpace:
    """The action space one experiment's policy acts in: the bounds, the grid, the rotation resolution and whether the
    offset head decodes the place inside the voxel. Encoding, decoding and the accuracies take it whole."""

    bounds: tuple
    voxel_size: int
    rotation_resolution: float
    translation_offset: bool = False  # model.translation_offset: the exact offset inside the voxel is decoded too

    @classmethod
    def of(cls, exp) -> ActionSpace:
        """The space of an experiment (:class:`mgwarp.schema.Experiment`)."""
        return cls(
            tuple(exp.data.bounds),
            int(exp.model.voxel_size),
            float(exp.model.rotation_resolution),
            bool(exp.model.translation_offset),
        )

    @property
    def rotation_bins(self) -> int:
        return rotation_bins(self.rotation_resolution)

    def encode(self, action: np.ndarray) -> dict[str, np.ndarray]:
        """:func:`encode_action` in this space."""
        return encode_action(action, self.bounds, self.voxel_size, self.rotation_resolution)

    def decode(self, trans_logits, rot_grip_logits, collide_logits, trans_offset=None) -> np.ndarray:
        """:func:`decode_action` in this space."""
        return decode_action(trans_logits, rot_grip_logits, collide_logits, self.bounds, self.rotation_resolution, trans_offset)

    def predicted(self, out: dict, sample: int = 0) -> np.ndarray:
        """:func:`predicted_action` in this space."""
        return predicted_action(out, self.bounds, self.rotation_resolution, sample)


__all__ = [
    "ActionSpace",
    "check_bounds",
    "decode_action",
    "discrete_euler_to_quat",
    "encode_action",
    "in_bounds",
    "point_to_voxel",
    "predicted_action",
    "quat_to_discrete_euler",
    "rotation_bins",
    "voxel_center",
]
