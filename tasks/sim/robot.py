"""The robot: a Franka-hand-like parallel gripper on a 6-DoF mount driven by joint targets.

The mount is one D6 joint to the world: three prismatic axes (world x, y, z) then three revolute axes in chain order
world z (yaw), x, y, applied to the "pointing down" orientation, so orientation = Rz(a) Rx(b) Ry(c) Q_DOWN. The chain
is singular only when the middle angle reaches +-90 degrees (approach axis along +-world y), which the motion layer
reports as unreachable. The body frame is RLBench's tip frame: origin between the finger pads, z the approach
direction, y the finger opening axis. Gravity is compensated on the gripper's bodies (MuJoCo gravcomp), as an arm's
controller would.

A full arm can replace it: anything with the :class:`Robot` interface (build, bind, pose targets, readings, boxes).
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np

from . import palette
from .scene import FRAME_DT
from mgwarp.geometry import Q_DOWN, euler_zxy_to_matrix, matrix_to_euler_zxy, quat_conj, quat_to_matrix, quat_normalize

FINGER_TRAVEL = 0.04  # per finger: 8 cm opening
# A release opens the fingers at this speed per finger (m/s), over several frames instead of in one:
# a held, turned jar lid let go in one 50 ms frame sprang back up to 23 deg and slid 7 mm, or not, on sub-mm differences
# (close_jar, docs/tasks.md); at 0.1 m/s one lid of 40 (seed 109) still unwound. Closing keeps the fast stroke every
# grasp was tuned with.
FINGER_OPEN_SPEED = 0.05
# Geometry in the tip frame (metres): finger pads from 1.5 cm past the tip frame back to the palm.
FINGER_HALF = np.array([0.011, 0.006, 0.027])
FINGER_Z = -0.012
PALM_HALF = np.array([0.03, 0.1, 0.03])
PALM_Z = FINGER_Z - FINGER_HALF[2] - PALM_HALF[2]
WRIST_HALF = np.array([0.03, 0.03, 0.05])  # the flange stub above the palm (what an arm would attach to)
WRIST_Z = PALM_Z - PALM_HALF[2] - WRIST_HALF[2]
MAX_MIDDLE_ANGLE = math.radians(80.0)


class Robot(Protocol):
    """Interface the tasks, motion layer and recorder use. Subclasses build their bodies into a Scene."""

    name: str = "robot"
    joint_names: list[str] = []
    body_ids: list[int] = []

    def build(self, scene, home_pose) -> None: ...
    def bind(self, sim) -> None: ...
    def set_pose_target(self, sim, pose, previous=None) -> None: ...
    def set_gripper_target(self, sim, open_: bool) -> None: ...
    def release_ramp(self, sim) -> list[np.ndarray]: ...
    def set_finger_targets(self, sim, targets) -> None: ...
    def tip_pose(self, sim) -> np.ndarray: ...
    def finger_positions(self, sim) -> np.ndarray: ...
    def joint_positions(self, sim) -> np.ndarray: ...
    def joint_velocities(self, sim) -> np.ndarray: ...
    def reachable(self, pose) -> str | None: ...
    def boxes_at(self, pose, opening: float): ...


class FloatingGripper(Robot):
    name = "floating_gripper"
    joint_names = ["mount_x", "mount_y", "mount_z", "mount_yaw", "mount_rx", "mount_ry", "finger_left", "finger_right"]

    def __init__(self):
        self.body_ids = []
        self.palm = self.fingers = None
        self._mount_joint = None
        self._finger_joints = []

    # ----------------------------------------------------------------------------------------------- building
    def build(self, scene, home_pose) -> None:
        import newton
        import warp as wp

        b = scene.builder
        pos = np.asarray(home_pose[:3], np.float64)
        quat = quat_normalize(home_pose[3:])
        self.palm = scene.add_link("gripper_palm", pos, quat, gravcomp=True)
        scene.add_box(self.palm, "palm", (0, 0, PALM_Z), None, PALM_HALF, palette.GRIPPER, density=1300.0)
        scene.add_box(self.palm, "wrist", (0, 0, WRIST_Z), None, WRIST_HALF, palette.GRIPPER, density=300.0)
        C = newton.ModelBuilder.JointDofConfig
        lin = [C(axis=a, target_ke=20000.0, target_kd=400.0, armature=0.1) for a in ((1, 0, 0), (0, 1, 0), (0, 0, 1))]
        ang = [C(axis=a, target_ke=1500.0, target_kd=30.0, armature=0.05) for a in ((0, 0, 1), (1, 0, 0), (0, 1, 0))]
        q0 = self.pose_to_joints(home_pose)
        self._mount_joint = b.add_joint_d6(
            -1,
            self.palm,
            linear_axes=lin,
            angular_axes=ang,
            parent_xform=wp.transform(wp.vec3(0.0, 0.0, 0.0), wp.quat_identity()),
            child_xform=wp.transform(wp.vec3(0.0, 0.0, 0.0), wp.quat(*quat_conj(Q_DOWN))),
            label="gripper_mount",
        )
        joints = [self._mount_joint]
        self.body_ids = [self.palm]
        for side, sign in (("left", 1.0), ("right", -1.0)):
            f = scene.add_link(f"gripper_finger_{side}", pos, quat, gravcomp=True)
            scene.add_box(
                f,
                f"finger_{side}",
                (0, sign * FINGER_HALF[1], FINGER_Z),
                None,
                FINGER_HALF,
                palette.FINGER,
                density=2000.0,
                mu=1.2,
            )
            j = b.add_joint_prismatic(
                self.palm,
                f,
                axis=(0.0, sign, 0.0),
                limit_lower=0.0,
                limit_upper=FINGER_TRAVEL,
                target_ke=8000.0,
                target_kd=180.0,
                armature=1.0,
                effort_limit=60.0,
                label=f"finger_{side}",
            )
            self._finger_joints.append(j)
            joints.append(j)
            self.body_ids.append(f)
        b.add_articulation(joints, label="gripper")
        self._home_q = q0  # applied in bind(): start at the home pose, open

    def bind(self, sim) -> None:
        self._qm = sim.q_index(self._mount_joint)
        self._qdm = sim.qd_index(self._mount_joint)
        self._qf = [sim.q_index(j) for j in self._finger_joints]
        self._qdf = [sim.qd_index(j) for j in self._finger_joints]
        # Initial joint coordinates and targets: home pose, open.
        q = sim.model.joint_q.numpy()
        q[self._qm : self._qm + 6] = self._home_q
        for i in self._qf:
            q[i] = FINGER_TRAVEL
        sim.model.joint_q.assign(q)
        sim.state.joint_q.assign(q)
        import newton

        newton.eval_fk(sim.model, sim.state.joint_q, sim.state.joint_qd, sim.state)
        sim.target[self._qm : self._qm + 6] = self._home_q
        for i in self._qf:
            sim.target[i] = FINGER_TRAVEL
        self._last = self._home_q.copy()

    # ----------------------------------------------------------------------------------------------- kinematics
    def pose_to_joints(self, pose, previous=None) -> np.ndarray:
        pose = np.asarray(pose, np.float64)
        R = quat_to_matrix(pose[3:]) @ quat_to_matrix(Q_DOWN).T
        prev_yaw = None if previous is None else float(previous[3])
        a, bb, c = matrix_to_euler_zxy(R, prefer_yaw=prev_yaw)
        if previous is not None:  # keep the third angle continuous too
            c += 2 * math.pi * round((float(previous[5]) - c) / (2 * math.pi))
        return np.array([pose[0], pose[1], pose[2], a, bb, c])

    def joints_to_pose(self, q) -> np.ndarray:
        from mgwarp.geometry import matrix_to_quat

        R = euler_zxy_to_matrix(q[3], q[4], q[5]) @ quat_to_matrix(Q_DOWN)
        return np.concatenate([np.asarray(q[:3], np.float64), matrix_to_quat(R)])

    def reachable(self, pose) -> str | None:
        """None when the mount can hold ``pose``, else the reason."""
        R = quat_to_matrix(pose[3:]) @ quat_to_matrix(Q_DOWN).T
        b = math.asin(max(-1.0, min(1.0, R[2, 1])))
        if abs(b) > MAX_MIDDLE_ANGLE:
            return f"orientation unreachable: mount middle angle {math.degrees(b):.0f} deg exceeds +-{math.degrees(MAX_MIDDLE_ANGLE):.0f}"
        return None

    # ----------------------------------------------------------------------------------------------- control
    def set_pose_target(self, sim, pose, previous=None) -> None:
        q = self.pose_to_joints(pose, previous=self._last if previous is None else previous)
        sim.target[self._qm : self._qm + 6] = q
        self._last = q

    def set_gripper_target(self, sim, open_: bool) -> None:
        self.set_finger_targets(sim, [FINGER_TRAVEL if open_ else 0.0] * len(self._qf))

    def release_ramp(self, sim) -> list[np.ndarray]:
        """Per-frame finger targets of a release from where the fingers are now to fully open at FINGER_OPEN_SPEED (the
        last one is FINGER_TRAVEL exactly; one frame when already open)."""
        q0 = self.finger_positions(sim)
        n = max(1, math.ceil(float(np.max(FINGER_TRAVEL - q0)) / (FINGER_OPEN_SPEED * FRAME_DT) - 1e-9))
        return [q0 + (k + 1) / n * (FINGER_TRAVEL - q0) for k in range(n)]

    def set_finger_targets(self, sim, targets) -> None:
        for i, t in zip(self._qf, targets, strict=True):
            sim.target[i] = float(t)

    # ----------------------------------------------------------------------------------------------- readings
    def tip_pose(self, sim) -> np.ndarray:
        p = sim.body_q()[self.palm].astype(np.float64)
        q = p[3:] / np.linalg.norm(p[3:])
        if q[3] < 0:
            q = -q
        return np.concatenate([p[:3], q])

    def finger_positions(self, sim) -> np.ndarray:
        q = sim.joint_q()
        return np.array([q[i] for i in self._qf])

    def joint_positions(self, sim) -> np.ndarray:
        q = sim.joint_q()
        return np.concatenate([q[self._qm : self._qm + 6], [q[i] for i in self._qf]])

    def joint_velocities(self, sim) -> np.ndarray:
        qd = sim.joint_qd()
        return np.concatenate([qd[self._qdm : self._qdm + 6], [qd[i] for i in self._qdf]])

    def boxes_at(self, pose, opening: float):
        """Oriented boxes (centre, R, half) of palm, wrist and fingers with the tip at ``pose`` and each finger at ``opening``."""
        p = np.asarray(pose[:3], np.float64)
        R = quat_to_matrix(pose[3:])
        out = [(p + R @ np.array([0, 0, PALM_Z]), R, PALM_HALF), (p + R @ np.array([0, 0, WRIST_Z]), R, WRIST_HALF)]
        for sign in (1.0, -1.0):
            out.append((p + R @ np.array([0, sign * (opening + FINGER_HALF[1]), FINGER_Z]), R, FINGER_HALF))
        return out
