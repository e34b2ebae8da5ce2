"""SE(3) augmentation: ranges, labels kept in bounds, and consistency of points, Gaussians, actions and cameras."""

from __future__ import annotations

import math

import numpy as np
import torch

from mgwarp.schema import AugmentConfig
from mgwarp.kernels.camera import invert_rigid, project
from mgwarp.rig import supervision_cameras
from mgwarp.kernels.lifting import lift_points
from mgwarp.synthetic import render_view
from mgwarp.geometry import quat_to_matrix
from mgwarp.models.actions import in_bounds
from mgwarp.training.augment import sample_transform, transform_action, transform_points, transform_quats_wxyz, transform_viewmat

BOUNDS = [-0.3, -0.5, 0.6, 0.7, 0.5, 1.6]


def test_transform_ranges_and_bounds():
    cfg = AugmentConfig()
    rng = np.random.default_rng(0)
    yaws, shifts = [], []
    for _ in range(300):
        a = rng.uniform([-0.25, -0.45, 0.65], [0.65, 0.45, 1.55])
        T = sample_transform(rng, a, BOUNDS, cfg)
        R = T[:3, :3]
        assert np.allclose(R @ R.T, np.eye(3)) and np.allclose(R[2], [0, 0, 1])  # yaw only
        yaw = math.degrees(math.atan2(R[1, 0], R[0, 0]))
        assert abs(yaw) <= 45 + 1e-9 and abs(yaw / 5 - round(yaw / 5)) < 1e-9  # 5 degree steps within +-45
        shift = T[:3, 3] - a + R @ a  # the translation applied after the yaw about the action's position
        assert np.all(np.abs(shift) <= 0.125 * 1.0 + 1e-9)
        moved = R @ a + T[:3, 3] - a  # the official pivot: the yaw leaves the action's position where it is, the shift moves it
        assert np.all(np.abs(moved) <= 0.125 * 1.0 + 1e-9)
        assert in_bounds(a + shift, BOUNDS) or np.allclose(T, np.eye(4))
        yaws.append(yaw)
        shifts.append(shift)
    assert len(set(np.round(yaws))) > 10 and np.std(shifts) > 0.03  # actually random
    # an action that no draw can keep inside (tiny bounds, action at a corner) is left unaugmented
    T = sample_transform(
        np.random.default_rng(1), [0, 0, 0], [0, 0, 0, 1e-3, 1e-3, 1e-3], AugmentConfig(translation=0.5, tries=3)
    )
    assert np.array_equal(T, np.eye(4))


def test_action_and_camera_transform_consistently():
    """The gripper's pixel in a supervision camera is unchanged when the action and the camera move with the scene."""
    rng = np.random.default_rng(3)
    vms, Ks = supervision_cameras(4, 64)
    a = np.array([0.25, 0.1, 1.0, 0.3, -0.2, 0.1, 0.9, 1.0, 0.0])
    a[3:7] /= np.linalg.norm(a[3:7])
    T = sample_transform(rng, a[:3], BOUNDS, AugmentConfig())
    assert not np.allclose(T, np.eye(4))
    a2 = transform_action(a, T)
    assert np.allclose(quat_to_matrix(a2[3:7]), T[:3, :3] @ quat_to_matrix(a[3:7]), atol=1e-6)
    assert a2[7] == a[7] and a2[8] == a[8]
    vm2 = transform_viewmat(vms, T)
    uv1, z1 = project(torch.tensor(a[None, None, :3]).float(), torch.tensor(vms).float(), torch.tensor(Ks).float())
    uv2, z2 = project(torch.tensor(a2[None, None, :3]).float(), torch.tensor(vm2).float(), torch.tensor(Ks).float())
    assert torch.allclose(uv1, uv2, atol=1e-3) and torch.allclose(z1, z2, atol=1e-5)
    # the gripper's orientation seen from the camera is unchanged too
    R1 = vms[0, :3, :3] @ quat_to_matrix(a[3:7])
    R2 = vm2[0, :3, :3] @ quat_to_matrix(a2[3:7])
    assert np.allclose(R1, R2, atol=1e-5)


def test_render_of_augmented_gaussians_from_augmented_cameras_equals_unaugmented_render():
    from mgwarp.splatting import rasterize

    view = render_view(32)
    lifted = lift_points(
        torch.from_numpy(view.depth)[None],
        torch.from_numpy(view.K).float()[None],
        torch.from_numpy(invert_rigid(view.viewmat)).float()[None],
        rgb=torch.from_numpy(view.rgb)[None],
    )
    keep = lifted.valid[0]
    means = lifted.points[0][keep]
    colors = lifted.colors[0][keep]
    N = means.shape[0]
    g = torch.Generator().manual_seed(0)
    quats = torch.nn.functional.normalize(torch.randn(N, 4, generator=g), dim=-1)  # anisotropic, so orientation matters
    scales = torch.rand(N, 3, generator=g) * 0.012 + 0.003
    opac = torch.rand(N, generator=g) * 0.5 + 0.4
    vms, Ks = supervision_cameras(3, 32)
    vms_t, Ks_t = torch.tensor(vms).float(), torch.tensor(Ks).float()
    ref = rasterize(means, quats, scales, opac, colors=colors, viewmats=vms_t, Ks=Ks_t, width=32, height=32)
    assert float(ref.alpha.mean()) > 0.3  # the scene fills the views
    T = sample_transform(np.random.default_rng(7), [0.2, 0.0, 1.0], BOUNDS, AugmentConfig())
    assert not np.allclose(T, np.eye(4))
    aug = rasterize(
        transform_points(means, T),
        transform_quats_wxyz(quats, T),
        scales,
        opac,
        colors=colors,
        viewmats=transform_viewmat(vms_t, T),
        Ks=Ks_t,
        width=32,
        height=32,
    )
    assert torch.allclose(aug.rgb, ref.rgb, atol=2e-3) and torch.allclose(aug.depth, ref.depth, atol=2e-3)
    # the official behaviour (cameras left where they were) renders a different picture: the test can fail
    stale = rasterize(
        transform_points(means, T),
        transform_quats_wxyz(quats, T),
        scales,
        opac,
        colors=colors,
        viewmats=vms_t,
        Ks=Ks_t,
        width=32,
        height=32,
    )
    assert (stale.rgb - ref.rgb).abs().mean() > 0.02
