"""drag stick (20 colours; "use the stick to drag the cube onto the _ target"): a hooked stick, a cube at the far side of
the table and four coloured targets nearer the robot; grasp the stick by its plain end, lower it so the pocket between
its shaft and hook closes around the cube's corner, and drag the cube onto the named target.

The stick is L-shaped (a straight stick pushing a cube at an angle to its faces spins it and lets it slide off the stick;
the pocket meets two faces of the cube face on, so any drag direction between their normals carries the cube along).

Success: the cube's centre is over the named target (within its square) and the cube lies on the table.
"""

from __future__ import annotations

import math

import numpy as np

from mgwarp.tasks.sim import palette
from mgwarp.tasks.sim.base import Task
from mgwarp.geometry import down_quat, quat_to_matrix, yaw_quat
from .layout import place_apart, rot2
from mgwarp.tasks.sim.motion import pose_action
from .parts import add_compound, quat_yaw
from mgwarp.tasks.sim.scene import TABLE_TOP

NUM_TARGETS = 4
STICK_HALF = (0.12, 0.008, 0.006)  # the shaft (local x); the hook at its far end points along local +y
HOOK_HALF = (0.008, 0.03, 0.006)
HOOK_POS = (STICK_HALF[0] - HOOK_HALF[0], STICK_HALF[1] + HOOK_HALF[1], 0.0)
STICK_COLOR = (0.55, 0.38, 0.2)
GRASP_FROM_END = 0.035  # grasp point, from the stick's near end
CUBE_HALF = 0.025
CUBE_COLOR = (0.85, 0.72, 0.5)
TARGET_HALF = 0.04
MAX_DRAGS = 3
# Between the lowered shaft's and hook's faces and the cube's. A policy's decoded targets are off by up to 5 mm per axis
# and 2.5 degrees of yaw (7 mm at the pocket, 17 cm from the grasp), and its grasp lands up to 7 mm off the expert's; with
# a 1 mm gap the lowered hook came down on the cube. Wider, the pocket still closes on the cube: a drag direction between
# the two face normals slides the cube along the shaft into the hook (or carries it on the shaft's face).
GAP = 0.012
# Stick bottom above the table while dragging (as measured in the hand before the carry; a decoded target 5 mm lower
# still clears it). Low, so the push does not tip the cube: one from 11-23 mm up rolled it over (a decoded target 3 mm
# higher plus the stick's ~2 degree tilt in the fingers). At 0 the expert's stick rubbed on the table and needed strokes.
HOVER = 0.004


def _face_yaw(quat) -> float:
    """Heading of a horizontal face normal of a cube lying on any face (the body axis nearest vertical is skipped)."""
    R = quat_to_matrix(quat)
    k = int(np.argmax(np.abs(R[2])))
    a = R[:, (k + 1) % 3]
    return math.atan2(a[1], a[0])


# The cube's centre when it sits in the pocket between the shaft and the hook (stick frame).
POCKET = np.array([HOOK_POS[0] - HOOK_HALF[0] - CUBE_HALF, STICK_HALF[1] + CUBE_HALF, 0.0])


class DragStick(Task):
    name = "drag_stick"
    variation_count = len(palette.COLOR_NAMES)

    def instruction(self, variation: int) -> str:
        return f"use the stick to drag the cube onto the {palette.COLOR_NAMES[self.check_variation(variation)]} target"

    def build(self, env, scene, variation, rng):
        color = palette.COLOR_NAMES[variation]
        others = [str(c) for c in rng.choice([c for c in palette.COLOR_NAMES if c != color], size=NUM_TARGETS - 1, replace=False)]
        colors = [color] + others
        xy = place_apart(rng, NUM_TARGETS, (0.0, 0.14), (-0.25, 0.25), 0.12)
        order = rng.permutation(NUM_TARGETS)
        targets = {}
        tyaw = rng.uniform(-0.3, 0.3)
        for slot, k in enumerate(order):
            x, y = xy[slot]
            scene.add_static_box(
                f"target_{colors[k]}",
                (x, y, TABLE_TOP + 0.0008),
                yaw_quat(tyaw),
                (TARGET_HALF, TARGET_HALF, 0.0008),
                palette.color(colors[k]),
                collides=False,
            )
            targets[colors[k]] = np.array([x, y])
        cube = (rng.uniform(0.32, 0.42), rng.uniform(-0.15, 0.15))
        scene.add_free_box(
            "obj_cube",
            (cube[0], cube[1], TABLE_TOP + CUBE_HALF),
            yaw_quat(rng.uniform(-math.pi / 4, math.pi / 4)),
            (CUBE_HALF,) * 3,
            CUBE_COLOR,
            mass=0.05,
            mu=0.5,
        )
        side = rng.choice([-1.0, 1.0])
        stick = (rng.uniform(0.12, 0.28), side * rng.uniform(0.33, 0.38))
        syaw = rng.uniform(-0.3, 0.3)
        add_compound(
            scene,
            "obj_stick",
            (stick[0], stick[1], TABLE_TOP + STICK_HALF[2]),
            yaw_quat(syaw),
            [("stick_shaft", (0, 0, 0), STICK_HALF, STICK_COLOR), ("stick_hook", HOOK_POS, HOOK_HALF, STICK_COLOR)],
            0.04,
            mu=0.8,
        )
        env.handles.update(targets=targets, target=color, target_yaw=tyaw)

    def expert(self, env):
        s = env.body_pose("obj_stick")
        syaw = quat_yaw(s[3:])
        ax = np.array([math.cos(syaw), math.sin(syaw)])
        # Grasp the shaft near its plain end, the gripper's x axis along the shaft towards the hook.
        g = s[:2] - ax * (STICK_HALF[0] - GRASP_FROM_END)
        gyaw = syaw
        q = down_quat(gyaw)
        z = TABLE_TOP + 2 * STICK_HALF[2] + 0.002  # fingertips 3 mm above the table
        grip = np.array([g[0], g[1], z])
        yield pose_action(grip + (0, 0, 0.08), q, True, False)
        yield pose_action(grip, q, False, True)
        yield pose_action(grip + (0, 0, 0.1), q, False, True)

        # Lay the hook's pocket around the cube's corner: the shaft's face behind the cube's face with normal f_a and the
        # hook's face behind its neighbour f_b (f_a turned +90 degrees), with d between them. Both faces then meet the cube
        # face on, so the drag carries it along d without spinning it or letting it slide along the stick. The cube still
        # tips over or slips out now and then (about one drag in eight): the expert then lifts the stick and drags again
        # from where the cube lies (at most MAX_DRAGS strokes).
        goal = env.handles["targets"][env.handles["target"]]
        for _ in range(MAX_DRAGS):
            cube_pose = env.body_pose("obj_cube")
            cube = cube_pose[:3]
            delta = goal - cube[:2]
            ad = math.atan2(delta[1], delta[0])
            cyaw = _face_yaw(cube_pose[3:])
            fa_ang = cyaw + math.floor((ad - cyaw) / (math.pi / 2)) * (math.pi / 2)  # the face normal just below d
            fa = np.array([math.cos(fa_ang), math.sin(fa_ang)])
            fb = np.array([-fa[1], fa[0]])
            heading = fa_ang - math.pi / 2  # stick x axis = -f_b, stick y axis = f_a
            pocket = cube[:2] - GAP * (fa + fb)  # where the pocket's cube position goes
            centre = pocket - rot2(heading) @ POCKET[:2]
            # Tip pose that puts the stick there, from where the stick sits in the hand now.
            tip, now = env.tip_pose(), env.body_pose("obj_stick")
            rel_yaw = quat_yaw(tip[3:]) - quat_yaw(now[3:])
            in_hand = rot2(quat_yaw(now[3:])).T @ (tip[:2] - now[:2])
            xy = centre + rot2(heading) @ in_hand
            dyaw = heading + rel_yaw
            dyaw += 2 * math.pi * round((quat_yaw(tip[3:]) - dyaw) / (2 * math.pi))
            qd = down_quat(dyaw)
            start = np.array([xy[0], xy[1], TABLE_TOP + HOVER + STICK_HALF[2] + tip[2] - now[2]])
            # The motion layer does not know the stick is held (its body origin is not between the fingers) and would take
            # it for an obstacle, so the carry at 10 cm (above everything but the held stick) ignores collisions.
            yield pose_action(start + (0, 0, 0.1), qd, False, True)
            yield pose_action(start, qd, False, True)
            end = start.copy()
            end[:2] += goal - pocket
            yield pose_action(end, qd, False, True)
            if self.success(env):
                break  # as RLBench's drag_stick, the demo ends with the drag (success does not ask for a release)
            yield pose_action(end + (0, 0, 0.1), qd, False, True)

    def success(self, env):
        p = env.body_pose("obj_cube")[:3]
        local = rot2(env.handles["target_yaw"]).T @ (p[:2] - env.handles["targets"][env.handles["target"]])
        return bool(np.all(np.abs(local) < TARGET_HALF) and p[2] < TABLE_TOP + CUBE_HALF + 0.01)

    def debug(self, env):
        p = env.body_pose("obj_cube")[:3]
        return {
            "cube_to_target": np.round(p[:2] - env.handles["targets"][env.handles["target"]], 3).tolist(),
            "z": round(p[2] - TABLE_TOP, 3),
        }
