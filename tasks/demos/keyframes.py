"""PerAct's keyframe heuristic (as in the official ManiGaussian / GNFactor / PerAct data loaders).

Frame i > 0 is a keyframe when the gripper open state changes, when it is the last frame, or when the robot has stopped:
all joint velocities within ``delta`` (0.1), the gripper state unchanged over frames i-2 .. i+1, i not the second to last
frame, and at least 4 frames since the previous stop. If the last two keyframes are adjacent frames, the second to last is
dropped.
"""

from __future__ import annotations

import numpy as np

STOP_DELTA = 0.1
STOP_BUFFER = 4


def _is_stopped(open_, vel, i, buffer, delta) -> bool:
    T = len(open_)
    next_is_not_final = i == T - 2
    unchanged = i < T - 2 and open_[i] == open_[i + 1] and open_[i] == open_[i - 1] and open_[i - 2] == open_[i - 1]
    small = bool(np.allclose(vel[i], 0.0, atol=delta))
    return buffer <= 0 and small and not next_is_not_final and unchanged


def discover_keyframes(gripper_open, joint_velocities, delta: float = STOP_DELTA) -> np.ndarray:
    """Keyframe indices [K] (int64, increasing) of a trajectory: gripper_open [T], joint_velocities [T, J]."""
    open_ = np.asarray(gripper_open)
    vel = np.asarray(joint_velocities, dtype=np.float64)
    T = len(open_)
    if open_.ndim != 1 or T < 2:
        raise ValueError(f"gripper_open: expected a 1-D trajectory of at least 2 frames, got shape {open_.shape}")
    if vel.ndim != 2 or vel.shape[0] != T:
        raise ValueError(f"joint_velocities: expected shape [{T}, J], got {vel.shape}")
    open_ = (open_ > 0.5).astype(np.int8)
    keys = []
    prev = open_[0]
    buffer = 0
    for i in range(T):
        stopped = _is_stopped(open_, vel, i, buffer, delta)  # i - 1, i - 2 wrap around at the start, as in PerAct
        buffer = STOP_BUFFER if stopped else buffer - 1
        last = i == T - 1
        if i != 0 and (open_[i] != prev or last or stopped):
            keys.append(i)
        prev = open_[i]
    if len(keys) > 1 and keys[-1] - 1 == keys[-2]:
        keys.pop(-2)
    return np.asarray(keys, dtype=np.int64)
