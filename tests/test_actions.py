"""Rotation labels: one label per pose under noise (nearest-bin rounding, gimbal-lock canonicalization), and round trips."""

import math

import numpy as np
import pytest
import torch

from mgwarp.tasks.library.furniture import facing_quat
from mgwarp.geometry import (
    down_quat,
    euler_xyz_to_matrix,
    matrix_to_euler_xyz,
    matrix_to_quat,
    quat_from_axis_angle,
    quat_mul,
    quat_to_matrix,
)
from mgwarp.models.actions import decode_action, discrete_euler_to_quat, encode_action, quat_to_discrete_euler

BOUNDS = [-0.3, -0.5, 0.6, 0.7, 0.5, 1.6]


def rotation_angle_deg(q1, q2) -> float:
    R = quat_to_matrix(q1).T @ quat_to_matrix(q2)
    return math.degrees(math.acos(np.clip((np.trace(R) - 1) / 2, -1, 1)))


def noisy(q, rng, scale=1e-4):
    """q turned by a random rotation of about ``scale`` rad."""
    axis = rng.normal(size=3)
    return quat_mul(quat_from_axis_angle(axis / np.linalg.norm(axis), scale * rng.uniform(0.5, 1.0)), q)


# Poses at bin centres: identity, 90 and 180 degree turns about each axis, gripper-down at several yaws, and the drawer grasp
# (exactly at the y = 90 degree gimbal lock) at the cabinet yaws the tasks use.
CENTRE_POSES = {
    "identity": np.array([0.0, 0.0, 0.0, 1.0]),
    **{
        f"{ax}{deg}": quat_from_axis_angle(np.eye(3)[i], math.radians(deg))
        for i, ax in enumerate("xyz")
        for deg in (90, 180, -90)
    },
    **{f"down{yaw}": down_quat(math.radians(yaw)) for yaw in (0, 45, 90, -90, 180, -135)},
    **{f"drawer{yaw}": facing_quat(math.radians(yaw)) for yaw in (0, 15, -20, 90, 180)},
}


@pytest.mark.parametrize("name", sorted(CENTRE_POSES))
def test_one_label_per_pose_under_noise(name):
    q = CENTRE_POSES[name]
    rng = np.random.default_rng(abs(hash(name)) % 2**32)
    base = quat_to_discrete_euler(q, 5.0)
    for _ in range(200):
        lab = quat_to_discrete_euler(noisy(q, rng), 5.0)
        assert np.array_equal(lab, base), f"{name}: {lab.tolist()} != {base.tolist()} under 1e-4 rad noise"
    assert rotation_angle_deg(q, discrete_euler_to_quat(base, 5.0)) < 1e-4  # a bin-centre pose decodes to itself


def test_gimbal_lock_is_canonical():
    """At y = +-90 deg only a -+ c is defined: the label puts all of it in x (c = 0), as SciPy does."""
    for b in (math.pi / 2, -math.pi / 2):
        for a, c in [(0.3, 0.0), (0.5, 0.2), (-1.0, 2.0), (3.0, -3.0)]:
            R = euler_xyz_to_matrix(np.array([a, b, c]))
            e = matrix_to_euler_xyz(R, lock_tol=1e-6)
            assert e[2] == 0.0 and abs(e[1] - b) < 1e-6
            assert np.allclose(euler_xyz_to_matrix(e), R, atol=1e-6)
    # the drawer grasp: two fresh decompositions 180 degrees apart no longer occur, and the label decodes near the pose
    rng = np.random.default_rng(3)
    for yaw in np.radians([0, 10, -25, 170]):
        q = facing_quat(yaw)
        labels = {tuple(quat_to_discrete_euler(noisy(q, rng, 1e-5), 5.0)) for _ in range(100)}
        assert len(labels) == 1
        assert rotation_angle_deg(q, discrete_euler_to_quat(np.array(labels.pop()), 5.0)) <= 2.5 * math.sqrt(3) + 1e-6


def test_round_trip_within_half_a_bin():
    """encode -> decode: each Euler angle within half a bin (2.5 deg) of the pose's own; inside the lock region (y bin +-90)
    the rotation within the y tilt plus half a bin about x (<= 2.5 * sqrt(2) deg). Flooring fails both."""
    rng = np.random.default_rng(0)
    for k in range(3000):
        e0 = rng.uniform(-math.pi, math.pi, 3)
        e0[1] = rng.uniform(-math.pi / 2, math.pi / 2) if k % 2 else rng.choice([-1, 1]) * rng.uniform(1.4, math.pi / 2)
        q = matrix_to_quat(euler_xyz_to_matrix(e0), positive_w=True)
        bins = quat_to_discrete_euler(q, 5.0)
        assert bins.shape == (3,) and bins.min() >= 0 and bins.max() < 72
        q2 = discrete_euler_to_quat(bins, 5.0)
        assert np.array_equal(quat_to_discrete_euler(q2, 5.0), bins)  # bin centres map back to their own bins
        e = np.degrees(matrix_to_euler_xyz(quat_to_matrix(q)))
        if abs(e[1]) < 87.5:
            err = (bins * 5.0 - 180.0 - e + 180.0) % 360.0 - 180.0
            assert np.all(np.abs(err) <= 2.5 + 1e-6), (e, bins)
        else:
            assert rotation_angle_deg(q, q2) <= 2.5 * math.sqrt(2) + 1e-6, (e, bins)
    # a pose 2.4 degrees either side of a bin centre about x decodes to that centre (floor moves -2.4 to the next bin)
    for d in (2.4, -2.4):
        q = quat_from_axis_angle((1, 0, 0), math.radians(d))
        assert rotation_angle_deg(q, discrete_euler_to_quat(quat_to_discrete_euler(q, 5.0), 5.0)) < 2.5


def test_encode_decode_action_round_trip():
    rng = np.random.default_rng(1)
    for _ in range(20):
        xyz = rng.uniform(BOUNDS[:3], BOUNDS[3:])
        q = matrix_to_quat(euler_xyz_to_matrix(rng.uniform(-math.pi, math.pi, 3) * [1, 0.5, 1]), positive_w=True)
        a = np.array([*xyz, *q, 1.0, 0.0])
        lab = encode_action(a, BOUNDS, 100, 5.0)
        trans = torch.zeros(100**3)
        trans[int(lab["trans"])] = 1
        rg = torch.zeros(3 * 72 + 2)
        for i in range(3):
            rg[i * 72 + int(lab["rot"][i])] = 1
        rg[3 * 72 + 1] = 1
        back = decode_action(trans, rg, torch.tensor([1.0, 0.0]), BOUNDS, 5.0)
        assert np.all(np.abs(back[:3] - xyz) <= 0.005 + 1e-6)  # within half a 1 cm voxel per axis
        assert rotation_angle_deg(q, back[3:7]) <= 7.5  # three half-bin Euler errors; the per-angle bound is tested above
        assert back[7] == 1 and back[8] == 0


@pytest.mark.parametrize("D", [40, 100])
def test_translation_offset_label_decodes_the_exact_point(D):
    """model.translation_offset: the label's offset inside its voxel, decoded at that voxel, gives the point back exactly;
    every offset lies within half a voxel; without an offset the decode is the centre (within half a voxel)."""
    rng = np.random.default_rng(3)
    for _ in range(50):
        xyz = rng.uniform(BOUNDS[:3], BOUNDS[3:])
        lab = encode_action(np.array([*xyz, 0, 0, 0, 1, 1.0, 0.0]), BOUNDS, D, 5.0)
        assert np.all(np.abs(lab["trans_offset"]) <= 0.5) and lab["trans_offset"].dtype == np.float32
        trans = torch.zeros(D**3)
        trans[int(lab["trans"])] = 1
        rg = torch.zeros(3 * 72 + 2)
        offset = torch.zeros(3, D**3)
        offset[:, int(lab["trans"])] = torch.as_tensor(lab["trans_offset"])
        exact = decode_action(trans, rg, torch.tensor([1.0, 0.0]), BOUNDS, 5.0, offset)
        centre = decode_action(trans, rg, torch.tensor([1.0, 0.0]), BOUNDS, 5.0)
        assert np.abs(exact[:3] - xyz).max() < 1e-5  # float32 offsets
        assert np.abs(centre[:3] - xyz).max() <= 0.5 / D + 1e-6 and np.abs(centre[:3] - xyz).max() > 1e-5
    offset[:, int(lab["trans"])] = 3.0  # an unclamped head's output: decoding stays inside the voxel
    far = decode_action(trans, rg, torch.tensor([1.0, 0.0]), BOUNDS, 5.0, offset)
    assert np.allclose(far[:3], centre[:3] + 0.5 * (np.array(BOUNDS[3:]) - BOUNDS[:3]) / D, atol=1e-6)
    with pytest.raises(ValueError, match="trans_offset: expected"):
        decode_action(trans, rg, torch.tensor([1.0, 0.0]), BOUNDS, 5.0, torch.zeros(3, 10))
