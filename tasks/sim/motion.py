"""The motion layer: executes RLBench-style end-effector pose actions in physics (stands in for RLBench's RRT-Connect).

An action is (position xyz, quaternion xyzw, gripper open 0/1, ignore collisions 0/1). The mount follows an interpolated
Cartesian path (arc-length trapezoid, orientation slerped along it) to the target pose, settles, then the gripper opens or
closes. With collisions not ignored the straight path is checked against the scene's boxes (the gripper's boxes swept along
it); if it collides, a lift-over path (up, across, down) at the lowest free height is used. A target outside the scene
bounds, an orientation the mount cannot hold, a target pose in collision or no free path raise :class:`PlanningError` with
the reason; nothing moves in that case.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mgwarp.geometry import obb_overlap, quat_angle, quat_normalize, quat_slerp, quat_to_matrix

from .scene import SCENE_BOUNDS

LINEAR_SPEED = 0.3  # m/s cruise
ANGULAR_SPEED = 1.2  # rad/s cruise
ACCEL_TIME = 0.05  # s to reach cruise speed (one frame, so a move starting right after a grasp is not a 'stop')
SETTLE_FRAMES = (2, 4)  # min, max frames waited at the target (fewer than PerAct's stop buffer of 4 + 1)
GRIPPER_FRAMES = (2, 8)
COLLISION_MARGIN = 0.004
SAMPLE_SPACING = 0.01
LIFT_STEP = 0.04


class PlanningError(Exception):
    """The motion layer cannot execute an action; ``reason`` says why."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


@dataclass
class Action:
    position: np.ndarray
    quaternion: np.ndarray
    open: bool
    ignore_collisions: bool

    @staticmethod
    def from_array(a) -> Action:
        a = np.asarray(a, np.float64).reshape(-1)
        if a.shape != (9,):
            raise ValueError(f"action: expected 9 values (xyz, quat xyzw, open, ignore_collisions), got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action: expected finite values, got {a.tolist()}")
        return Action(a[:3].copy(), quat_normalize(a[3:7]), bool(a[7] > 0.5), bool(a[8] > 0.5))

    def to_array(self) -> np.ndarray:
        return np.concatenate([self.position, self.quaternion, [float(self.open), float(self.ignore_collisions)]]).astype(
            np.float32
        )

    @property
    def pose(self) -> np.ndarray:
        return np.concatenate([self.position, self.quaternion])


def pose_action(pos, quat, open_: bool, ignore: bool) -> Action:
    return Action(np.asarray(pos, np.float64), quat_normalize(quat), bool(open_), bool(ignore))


# ------------------------------------------------------------------------------------------------ collision checks
def _gripper_hits(robot, pose, opening, obstacles):
    for c, R, h in robot.boxes_at(pose, opening):
        r = float(np.sum(np.abs(R) @ h))  # bounding sphere-ish radius of the gripper box
        for oc, oR, oh, _body, name in obstacles:
            orad = float(np.linalg.norm(oh))
            if np.linalg.norm(oc - c) > r + orad + COLLISION_MARGIN:
                continue
            if obb_overlap(c, R, h, oc, oR, oh, margin=COLLISION_MARGIN):
                return name
    return None


def _path_hits(robot, poses, opening, obstacles, allow_start_contact=True):
    """Name of the first obstacle hit along sampled poses; contact at the very start (leaving it) is allowed."""
    leaving = allow_start_contact
    for p in poses:
        hit = _gripper_hits(robot, p, opening, obstacles)
        if hit is None:
            leaving = False
        elif not leaving:
            return hit
    return None


def _sample(waypoints, spacing=SAMPLE_SPACING):
    out = []
    for a, b in zip(waypoints[:-1], waypoints[1:]):
        d = max(np.linalg.norm(b[:3] - a[:3]), quat_angle(a[3:], b[3:]) * 0.1)
        n = max(1, int(math.ceil(d / spacing)))
        for i in range(1, n + 1):
            t = i / n
            out.append(np.concatenate([a[:3] + t * (b[:3] - a[:3]), quat_slerp(a[3:], b[3:], t)]))
    return out


def held_bodies(sim, robot) -> set[int]:
    """Dynamic bodies between the fingers (carried, so they move with the gripper and are not obstacles)."""
    pose = robot.tip_pose(sim)
    R = quat_to_matrix(pose[3:])
    opening = float(np.mean(robot.finger_positions(sim)))
    bq = sim.body_q()
    out = set()
    for name, body in sim.scene.bodies.items():
        if body in robot.body_ids or not name.startswith("obj"):
            continue
        local = R.T @ (bq[body, :3] - pose[:3])
        if abs(local[0]) < 0.03 and abs(local[1]) < opening + 0.012 and -0.045 < local[2] < 0.03:
            out.add(body)
    return out


def plan(sim, robot, action: Action, bounds=SCENE_BOUNDS) -> list[np.ndarray]:
    """Waypoint poses from the current tip pose to the action's pose, or PlanningError."""
    goal = action.pose
    lo, hi = np.asarray(bounds[:3]), np.asarray(bounds[3:])
    if np.any(goal[:3] < lo) or np.any(goal[:3] > hi):
        raise PlanningError(f"target {np.round(goal[:3], 3).tolist()} is outside the scene bounds {list(bounds)}")
    why = robot.reachable(goal)
    if why:
        raise PlanningError(why)
    start = robot.tip_pose(sim)
    straight = [start, goal]
    if action.ignore_collisions:
        return straight
    held = held_bodies(sim, robot)
    obstacles = [o for o in sim.world_boxes() if o[3] not in held]
    opening = float(np.mean(robot.finger_positions(sim)))
    hit = _gripper_hits(robot, goal, opening, obstacles)
    if hit is not None:
        raise PlanningError(f"target pose collides with {hit}")
    hit = _path_hits(robot, _sample(straight), opening, obstacles)
    if hit is None:
        return straight
    z = max(start[2], goal[2]) + LIFT_STEP
    while z <= hi[2]:
        up = np.concatenate([start[:3], start[3:]])
        up[2] = z
        over = np.concatenate([goal[:3], goal[3:]])
        over[2] = z
        path = [start, up, over, goal]
        if _path_hits(robot, _sample(path), opening, obstacles) is None:
            return path
        z += LIFT_STEP
    raise PlanningError(f"no collision-free path: the straight path hits {hit} and no lift-over height below {hi[2]} m is free")


def _profile(length: float, duration_floor: float, dt: float) -> np.ndarray:
    """Arc-length fractions at each frame of a trapezoidal velocity profile (unit path)."""
    if length <= 1e-9:
        return np.ones(1)
    ta = ACCEL_TIME
    v = 1.0 / max(duration_floor - ta, 1e-6)  # cruise speed in path-fractions per second
    T = 1.0 / v + ta
    n = max(1, int(math.ceil(T / dt)))
    t = np.arange(1, n + 1) * dt
    t = np.minimum(t, T)
    s = np.where(t < ta, 0.5 * v / ta * t**2, np.where(t > T - ta, 1.0 - 0.5 * v / ta * (T - t) ** 2, v * (t - ta / 2)))
    s[-1] = 1.0
    return np.clip(s, 0.0, 1.0)


def trajectory(waypoints, dt: float) -> list[np.ndarray]:
    """Per-frame target poses along the waypoint polyline."""
    seg_len = []
    for a, b in zip(waypoints[:-1], waypoints[1:]):
        seg_len.append(max(np.linalg.norm(b[:3] - a[:3]) / LINEAR_SPEED, quat_angle(a[3:], b[3:]) / ANGULAR_SPEED))
    total = float(sum(seg_len))
    if total < 1e-6:
        return []
    fr = _profile(1.0, total + ACCEL_TIME, dt)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)]) / total
    out = []
    for s in fr:
        k = min(int(np.searchsorted(cum, s, side="right") - 1), len(seg_len) - 1)
        t = 0.0 if seg_len[k] == 0 else (s - cum[k]) / (cum[k + 1] - cum[k])
        a, b = waypoints[k], waypoints[k + 1]
        out.append(np.concatenate([a[:3] + t * (b[:3] - a[:3]), quat_slerp(a[3:], b[3:], t)]))
    return out
