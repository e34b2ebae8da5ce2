"""Camera conventions: OpenCV axes, world-to-camera viewmats, pixel centres, the rig."""

import numpy as np
import pytest
import torch

from mgwarp import rig
from mgwarp.kernels import camera


def test_look_at_axes_are_opencv():
    V = rig.look_at([2.0, 0.0, 1.0], [0.0, 0.0, 1.0])
    # The target is straight ahead (+z), world up appears as -y (y points down), and the frame is right-handed.
    p = V @ np.array([0.0, 0.0, 1.0, 1.0])
    np.testing.assert_allclose(p[:3], [0, 0, 2], atol=1e-12)
    up = V[:3, :3] @ np.array([0, 0, 1.0])
    np.testing.assert_allclose(up, [0, -1, 0], atol=1e-12)
    assert np.isclose(np.linalg.det(V[:3, :3]), 1.0)
    with pytest.raises(ValueError, match="parallel"):
        rig.look_at([0, 0, 2], [0, 0, 0])


def test_project_pixel_centre_and_invert():
    K = rig.intrinsics_from_fov(60, 10, 10)
    V = rig.look_at([0, 0, 0], [0, 0, 1], up=[0, -1, 0])
    uv, z = camera.project(torch.tensor([[[0.0, 0.0, 3.0]]], dtype=torch.float64), torch.tensor(V)[None], torch.tensor(K)[None])
    np.testing.assert_allclose(uv[0, 0].numpy(), [5.0, 5.0])  # the optical axis hits the corner of 4 pixels
    assert float(z) == 3.0
    T = rig.look_at([1, 2, 3], [0, 0, 0])
    np.testing.assert_allclose(camera.invert_rigid(T) @ T, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(camera.invert_rigid(torch.tensor(T)).numpy(), np.linalg.inv(T), atol=1e-12)


def test_opencv_to_opengl_flips_view_axis():
    c2w = camera.invert_rigid(rig.look_at([2.0, 0.0, 1.0], [0.0, 0.0, 1.0]))
    gl = camera.opencv_to_opengl(c2w)
    np.testing.assert_allclose(gl[:3, :3] @ [0, 0, -1], [-1, 0, 0], atol=1e-12)  # GL looks along its local -z
    np.testing.assert_allclose(gl[:3, :3] @ [0, 1, 0], [0, 0, 1], atol=1e-12)  # and +y is up


def test_rig_supervision_views_exclude_front_and_look_at_target():
    V, K = rig.supervision_cameras(20, 128)
    assert V.shape == (20, 4, 4) and K.shape == (20, 3, 3)
    front, _ = rig.front_camera(128)
    eyes = camera.invert_rigid(V)[:, :3, 3]
    assert np.all(np.linalg.norm(eyes - camera.invert_rigid(front)[:3, 3], axis=1) > 0.02)
    np.testing.assert_allclose(eyes[:, 2], rig.FRONT_EYE[2])
    tgt = (V @ np.array([*rig.RIG_TARGET, 1.0]))[:, :3]
    np.testing.assert_allclose(tgt[:, :2], 0, atol=1e-9)  # the target is on every optical axis
    with pytest.raises(ValueError, match="count"):
        rig.supervision_cameras(0, 128)


def test_intrinsics_errors():
    with pytest.raises(ValueError, match="fov_y_deg"):
        rig.intrinsics_from_fov(0, 10, 10)
    with pytest.raises(ValueError, match="focal"):
        camera.check_intrinsics(torch.zeros(2, 3, 3))
