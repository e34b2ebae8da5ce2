"""PerAct's keyframe heuristic on synthetic trajectories."""

import numpy as np
import pytest

from mgwarp.tasks.demos.keyframes import discover_keyframes


def moving(T, J=3, v=0.5):
    return np.full((T, J), v)


def test_gripper_change_and_last_frame():
    T = 30
    vel = moving(T)
    open_ = np.ones(T)
    open_[12:] = 0
    assert discover_keyframes(open_, vel).tolist() == [12, 29]


def test_stop_gives_one_keyframe_per_dwell_and_buffer():
    T = 40
    vel = moving(T)
    vel[10:13] = 0.0  # a 3-frame stop: one keyframe at its first frame
    vel[25:26] = 0.01
    open_ = np.ones(T)
    assert discover_keyframes(open_, vel).tolist() == [10, 25, 39]


def test_long_dwell_repeats_after_the_buffer():
    T = 30
    vel = moving(T)
    vel[10:22] = 0.0  # stopped 12 frames: keyframes every 5 frames (buffer 4)
    assert discover_keyframes(np.ones(T), vel).tolist() == [10, 15, 20, 29]


def test_no_stop_next_to_a_gripper_change():
    T = 30
    vel = moving(T)
    vel[14:17] = 0.0
    open_ = np.ones(T)
    open_[15:] = 0  # change at 15; frames 14..16 see the change within i-2..i+1
    assert discover_keyframes(open_, vel).tolist() == [15, 29]


def test_adjacent_last_keyframes_drop_the_second_to_last():
    T = 20
    vel = moving(T)
    vel[18:] = 0.0  # stop at 18 is blocked (i == T-2), so no duplicate anyway
    open_ = np.ones(T)
    open_[18:] = 0  # change at 18, last at 19: adjacent -> 18 dropped
    assert discover_keyframes(open_, vel).tolist() == [19]


def test_threshold_is_per_joint_absolute():
    T = 20
    vel = moving(T)
    vel[8] = [0.05, -0.09, 0.0]
    vel[12] = [0.05, -0.11, 0.0]  # one joint above 0.1: not stopped
    assert discover_keyframes(np.ones(T), vel).tolist() == [8, 19]


def test_bad_input():
    with pytest.raises(ValueError, match="joint_velocities"):
        discover_keyframes(np.ones(10), np.zeros((9, 3)))
    with pytest.raises(ValueError, match="gripper_open"):
        discover_keyframes(np.ones(1), np.zeros((1, 3)))
