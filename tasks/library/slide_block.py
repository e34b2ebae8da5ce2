"""slide block (4 target colours; "slide the block to _ target"): push a block onto the named of four coloured targets."""

from __future__ import annotations

import math

import numpy as np

from mgwarp.tasks.sim import palette
from mgwarp.tasks.sim.base import Task
from mgwarp.geometry import down_quat, quat_from_axis_angle, quat_mul, quat_to_matrix, yaw_quat
from .layout import rot2
from mgwarp.tasks.sim.motion import pose_action
from mgwarp.tasks.sim.robot import FINGER_HALF, FINGER_Z
from mgwarp.tasks.sim.scene import TABLE_TOP

TARGET_COLORS = ("green", "blue", "rose", "yellow")
BLOCK_HALF = 0.025
BLOCK_HALF_Z = 0.015  # a flat block (5 x 5 x 3 cm): a pushed 5 cm cube tipped over its leading bottom edge and rolled a face
# or two (5-10 cm) past where the push left it, depending on how a push 3-5 mm off met it; a box this low tips only at
# bottom friction above 1.7 (half length / centre height), a cube at 1.0
TARGET_HALF = 0.045
TARGET_DIST = 0.15
SHORT = 0.015  # the push stops the block centre this far before the target's centre (its near edge is TARGET_HALF away)
LEAN = math.radians(25.0)  # fingers tilted forward while pushing
PUSH_LOW = 0.008  # the fingers' lowest edge above the table while pushing


class SlideBlock(Task):
    name = "slide_block"
    variation_count = 4

    def instruction(self, variation: int) -> str:
        return f"slide the block to {TARGET_COLORS[self.check_variation(variation)]} target"

    def build(self, env, scene, variation, rng):
        c = np.array([rng.uniform(0.1, 0.22), rng.uniform(-0.1, 0.1)])
        yaw = rng.uniform(-0.4, 0.4)
        R = rot2(yaw)
        dirs = [np.array(d, float) for d in ((1, 0), (0, 1), (-1, 0), (0, -1))]
        order = rng.permutation(4)  # which colour sits on which side
        targets = {}
        for side, k in enumerate(order):
            p = c + R @ (TARGET_DIST * dirs[side])
            name = TARGET_COLORS[k]
            scene.add_static_box(
                f"target_{name}",
                (p[0], p[1], TABLE_TOP + 0.0008),
                yaw_quat(yaw),
                (TARGET_HALF, TARGET_HALF, 0.0008),
                palette.color(name),
                collides=False,
            )
            targets[name] = p
        scene.add_free_box(
            "obj_block",
            (c[0], c[1], TABLE_TOP + BLOCK_HALF_Z),
            yaw_quat(yaw),
            (BLOCK_HALF, BLOCK_HALF, BLOCK_HALF_Z),
            palette.color("red"),
            mass=0.1,
            mu=0.5,
        )
        env.handles.update(targets=targets, yaw=yaw, target=TARGET_COLORS[variation])

    def expert(self, env):
        block = env.body_pose("obj_block")[:3]
        goal = env.handles["targets"][env.handles["target"]]
        d = goal - block[:2]
        d /= np.linalg.norm(d)
        # Fingers closed, leaning forward (fingertips ahead, about the fingers' opening axis): only their front-bottom edge
        # meets the block, low on its face, well below the height where a push tips it over its leading bottom edge.
        q = quat_mul(down_quat(math.atan2(d[1], d[0])), quat_from_axis_angle((0.0, 1.0, 0.0), LEAN))
        R = quat_to_matrix(q)
        corners = [R @ np.array([sx * FINGER_HALF[0], 0.0, FINGER_Z + FINGER_HALF[2]]) for sx in (1, -1)]
        front = max(float(c[:2] @ d) for c in corners)  # the fingers' leading edge ahead of the tip frame, along d
        z = TABLE_TOP + PUSH_LOW - min(float(c[2]) for c in corners)
        start = block[:2] - d * (BLOCK_HALF + front + 0.012)
        yield pose_action((start[0], start[1], z + 0.12), q, False, False)
        yield pose_action((start[0], start[1], z), q, False, True)
        # The push stops the block past the target's near edge, short of its centre: room inside the 9 cm target for the
        # run-on after the fingers stop, and for a decoded push's 5 mm error.
        end = goal - d * (BLOCK_HALF + front + SHORT)
        yield pose_action((end[0], end[1], z), q, False, True)

    def success(self, env):
        p = env.body_pose("obj_block")[:3]
        R = rot2(env.handles["yaw"])
        local = R.T @ (p[:2] - env.handles["targets"][env.handles["target"]])
        return bool(np.all(np.abs(local) < TARGET_HALF) and p[2] < TABLE_TOP + BLOCK_HALF_Z + 0.01)
