"""stack blocks (60 variations: 20 colours x 2-4 blocks; "stack _ _ blocks"): stack N blocks of the named colour on the
green base. Four blocks of the target colour and four distractors of another colour lie on the table."""

from __future__ import annotations

import math

import numpy as np

from mgwarp.tasks.sim import palette
from mgwarp.tasks.sim.base import Task
from mgwarp.geometry import down_quat, yaw_quat
from .layout import place_apart
from mgwarp.tasks.sim.motion import pose_action
from mgwarp.tasks.sim.scene import TABLE_TOP

COUNTS = (2, 3, 4)
NUMBERS = {2: "two", 3: "three", 4: "four"}
BLOCK_HALF = 0.02
BASE_HALF = (0.05, 0.05, 0.005)
PER_COLOR = 4


class StackBlocks(Task):
    name = "stack_blocks"
    variation_count = len(palette.COLOR_NAMES) * len(COUNTS)

    def _split(self, variation):
        v = self.check_variation(variation)
        return palette.COLOR_NAMES[v // len(COUNTS)], COUNTS[v % len(COUNTS)]

    def instruction(self, variation: int) -> str:
        color, n = self._split(variation)
        return f"stack {NUMBERS[n]} {color} blocks"

    def build(self, env, scene, variation, rng):
        color, n = self._split(variation)
        distract = str(rng.choice([c for c in palette.COLOR_NAMES if c not in (color, "green")]))
        xy = place_apart(rng, 1 + 2 * PER_COLOR, (-0.08, 0.38), (-0.3, 0.3), 0.1)
        base = xy[0]
        scene.add_static_box("stack_base", (base[0], base[1], TABLE_TOP + BASE_HALF[2]), None, BASE_HALF, palette.color("green"))
        targets = []
        for i in range(2 * PER_COLOR):
            c = color if i < PER_COLOR else distract
            name = f"obj_block{i}"
            yaw = rng.uniform(-math.pi / 4, math.pi / 4)
            scene.add_free_box(
                name,
                (xy[1 + i][0], xy[1 + i][1], TABLE_TOP + BLOCK_HALF),
                yaw_quat(yaw),
                (BLOCK_HALF,) * 3,
                palette.color(c),
                mass=0.05,
                mu=0.9,
            )
            if i < PER_COLOR:
                targets.append(name)
        env.handles.update(base=np.array([base[0], base[1], TABLE_TOP + 2 * BASE_HALF[2]]), targets=targets, count=n)

    def expert(self, env):
        base = env.handles["base"]
        # Nearest target blocks to the base first (shortest carries).
        names = sorted(env.handles["targets"], key=lambda b: float(np.linalg.norm(env.body_pose(b)[:2] - base[:2])))
        chosen = names[: env.handles["count"]]
        for level, name in enumerate(chosen):
            p = env.body_pose(name)
            yaw = _grasp_yaw(p[3:])
            q = down_quat(yaw)
            top = p[:3] + (0, 0, BLOCK_HALF)
            # Six keyframes a block, five for the last (RLBench's demos average 14.6 for 2-4 blocks): above it, down
            # with the fingers closing on arrival, lift, above the stack, down with the fingers opening on arrival, up.
            yield pose_action(top + (0, 0, 0.08), q, True, False)
            yield pose_action(p[:3] + (0, 0, 0.004), q, False, True)
            yield pose_action(p[:3] + (0, 0, 0.06 + (level + 1) * 2 * BLOCK_HALF), q, False, True)
            place = base + (0, 0, BLOCK_HALF + level * 2 * BLOCK_HALF + 0.006)
            qp = down_quat(0.0)
            yield pose_action(place + (0, 0, 0.06), qp, False, False)
            yield pose_action(place, qp, True, True)
            if level + 1 < len(chosen):
                # Straight up off the stack before the next approach: the open fingers still straddle the block just
                # released, which the planner counts as held (not an obstacle). After the last block the task is done.
                yield pose_action(place + (0, 0, 0.06), qp, True, True)

    def success(self, env):
        base = env.handles["base"]
        on = 0
        for name in env.handles["targets"]:
            p = env.body_pose(name)[:3]
            if np.all(np.abs(p[:2] - base[:2]) < BASE_HALF[0]) and p[2] > base[2]:
                on += 1
        return on >= env.handles["count"]


def _grasp_yaw(quat) -> float:
    """Yaw (mod 90 degrees, nearest to 0) that lines the fingers up with a block's faces."""
    x, y, z, w = quat
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return (yaw + math.pi / 4) % (math.pi / 2) - math.pi / 4
