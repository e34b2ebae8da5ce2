"""slide block (4 target colours; "slide the block to _ target"): push a block onto the named of four coloured targets."""

from __future__ import annotations

import math

import numpy as np

from . import palette
from .base import Task
from .geometry import down_quat, yaw_quat
from .layout import rot2
from .motion import pose_action
from .robot import FINGER_HALF
from .scene import TABLE_TOP

TARGET_COLORS = ("green", "blue", "rose", "yellow")
BLOCK_HALF = 0.025
TARGET_HALF = 0.045
TARGET_DIST = 0.15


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
            scene.add_static_box(f"target_{name}", (p[0], p[1], TABLE_TOP + 0.0008), yaw_quat(yaw), (TARGET_HALF, TARGET_HALF, 0.0008),
                                 palette.color(name), collides=False)
            targets[name] = p
        scene.add_free_box("obj_block", (c[0], c[1], TABLE_TOP + BLOCK_HALF), yaw_quat(yaw), (BLOCK_HALF,) * 3, palette.color("red"), mass=0.1, mu=0.5)
        env.handles.update(targets=targets, yaw=yaw, target=TARGET_COLORS[variation])

    def expert(self, env):
        block = env.body_pose("obj_block")[:3]
        goal = env.handles["targets"][env.handles["target"]]
        d = goal - block[:2]
        d /= np.linalg.norm(d)
        q = down_quat(math.atan2(d[1], d[0]))
        back = BLOCK_HALF + FINGER_HALF[0] + 0.012
        z = TABLE_TOP + 0.026  # fingertips 1 cm above the table
        start = block[:2] - d * back
        yield pose_action((start[0], start[1], z + 0.12), q, False, False)
        yield pose_action((start[0], start[1], z), q, False, True)
        end = goal - d * (BLOCK_HALF + FINGER_HALF[0])
        yield pose_action((end[0], end[1], z), q, False, True)

    def success(self, env):
        p = env.body_pose("obj_block")[:3]
        R = rot2(env.handles["yaw"])
        local = R.T @ (p[:2] - env.handles["targets"][env.handles["target"]])
        return bool(np.all(np.abs(local) < TARGET_HALF) and p[2] < TABLE_TOP + BLOCK_HALF + 0.01)
