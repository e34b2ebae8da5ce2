"""The HDF5 episode format: round trip, depth in millimetres, validation, atomic writes."""

import numpy as np
import pytest

from mgwarp.data.episode import CameraStream, Episode, depth_to_mm, file_sha256, mm_to_depth, read_episode, write_episode


def _unit_quats(a):
    a[:, 3:7] /= np.linalg.norm(a[:, 3:7], axis=1, keepdims=True)  # poses and actions hold unit quaternions (validate)
    return a


def make_episode(T=6, H=8, V=2, rng=None):
    rng = rng or np.random.default_rng(0)
    depth = rng.uniform(0.3, 2.0, (T, H, H)).astype(np.float32)
    depth[0, 0, 0] = 0.0
    return Episode(
        task="open_drawer",
        variation=1,
        instruction="open the middle drawer",
        seed=7,
        split="train",
        success=True,
        dt=0.1,
        gripper_pose=_unit_quats(rng.normal(size=(T, 7))).astype(np.float32),
        gripper_open=np.ones(T, np.float32),
        finger_positions=rng.uniform(0, 0.04, (T, 2)).astype(np.float32),
        joint_positions=rng.normal(size=(T, 8)).astype(np.float32),
        joint_velocities=rng.normal(size=(T, 8)).astype(np.float32),
        ignore_collisions=np.zeros(T, np.float32),
        keyframes=np.array([2, T - 1]),
        actions=_unit_quats(rng.normal(size=(2, 9))).astype(np.float32),
        cameras={
            "front": CameraStream(
                rgb=rng.integers(0, 255, (T, H, H, 3), dtype=np.uint8), depth=depth, K=np.eye(3), viewmat=np.eye(4)
            )
        },
        view_frames=np.array([0, 2, T - 1]),
        view_rgb=rng.integers(0, 255, (3, V, H, H, 3), dtype=np.uint8),
        view_depth=rng.uniform(0.3, 2.0, (3, V, H, H)).astype(np.float32),
        view_K=np.repeat(np.eye(3)[None], V, 0),
        view_viewmat=np.repeat(np.eye(4)[None], V, 0),
    )


def test_round_trip(tmp_path):
    ep = make_episode()
    p = write_episode(tmp_path / "a" / "episode_0000.h5", ep)
    back = read_episode(p)
    assert (back.task, back.variation, back.instruction, back.seed, back.success) == (ep.task, 1, ep.instruction, 7, True)
    np.testing.assert_array_equal(back.keyframes, ep.keyframes)
    np.testing.assert_array_equal(back.cameras["front"].rgb, ep.cameras["front"].rgb)
    np.testing.assert_allclose(back.cameras["front"].depth, ep.cameras["front"].depth, atol=5e-4)
    assert back.cameras["front"].depth[0, 0, 0] == 0.0
    np.testing.assert_allclose(back.view_depth, ep.view_depth, atol=5e-4)
    np.testing.assert_array_equal(back.view_rgb, ep.view_rgb)
    np.testing.assert_array_equal(back.actions, ep.actions)
    assert not list(p.parent.glob(".*.tmp"))  # the temporary name is gone
    assert len(file_sha256(p)) == 64
    light = read_episode(p, images=False)
    assert light.view_rgb is None and light.num_frames == ep.num_frames


def test_depth_millimetres_handles_invalid():
    mm = depth_to_mm(np.array([0.0, -1.0, np.nan, np.inf, 1.2346, 70.0]))
    assert mm.dtype == np.uint16 and mm.tolist() == [0, 0, 0, 0, 1235, 0]
    np.testing.assert_allclose(mm_to_depth(np.array([1500], np.uint16)), [1.5])
    # the float64 form it replaced, on float32 and float64 images with invalid values and the range's edges
    rng = np.random.default_rng(0)
    for dtype in (np.float32, np.float64):
        d = (rng.random((7, 33, 35)) * 70.0 - 2.0).astype(dtype)
        d.flat[:8] = [np.nan, np.inf, -np.inf, 0.0, 65.535, 65.5355, 0.0005, 0.0015]
        ref = np.nan_to_num(np.asarray(d, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
        ref = np.round(np.where((ref > 0) & (ref <= 65.535), ref, 0.0) * 1000.0).astype(np.uint16)
        np.testing.assert_array_equal(depth_to_mm(d), ref)
    assert depth_to_mm(np.array([[2]], np.int64)).tolist() == [[2000]]


def test_validation_names_the_field(tmp_path):
    ep = make_episode()
    ep.keyframes = np.array([3, 2])
    with pytest.raises(ValueError, match="episode.keyframes"):
        write_episode(tmp_path / "x.h5", ep)
    ep = make_episode()
    ep.actions = np.zeros((2, 8))
    with pytest.raises(ValueError, match="episode.actions"):
        write_episode(tmp_path / "x.h5", ep)
    assert not list(tmp_path.iterdir())


def test_failed_write_leaves_nothing(tmp_path, monkeypatch):
    import mgwarp.data.episode as E

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(E, "depth_to_mm", boom)
    with pytest.raises(RuntimeError):
        write_episode(tmp_path / "x.h5", make_episode())
    assert not list(tmp_path.iterdir())


def test_atomic_writes_get_umask_permissions(tmp_path):
    import os

    from mgwarp import io

    umask = os.umask(0o022)  # the process's umask, read from the OS (os.umask sets and returns the old one)
    os.umask(umask)
    p = tmp_path / "x.txt"
    io.atomic_write_text(p, "hi")
    assert p.read_text() == "hi"
    assert (os.stat(p).st_mode & 0o777) == (0o666 & ~umask)
    with open(tmp_path / "plain.txt", "w") as f:  # what an ordinary open() gives: atomic writes do not change permissions
        f.write("hi")
    assert (os.stat(p).st_mode & 0o777) == (os.stat(tmp_path / "plain.txt").st_mode & 0o777)
