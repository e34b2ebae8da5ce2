"""turn tap (2 placements: left/right; "turn _ tap"): a faucet with two lever handles on revolute joints; turn the named one.

The faucet faces the robot (-x); "left" is the robot's left (+y of the faucet frame). Each handle is a lever bar on a
vertical revolute joint with a 100 degree range in its opening direction (the left tap opens counter-clockwise seen from
above, the right one clockwise). The expert grasps the bar over its axis and turns the wrist a quarter turn (the demonstration ends
there, holding the handle, as RLBench's does). Success:
the named handle turned past 60 degrees while the other stays within 15 degrees of closed.
"""

from __future__ import annotations

import math

import numpy as np

from mgwarp.tasks.sim.base import Task
from mgwarp.geometry import down_quat, yaw_quat, yawed_frame
from mgwarp.tasks.sim.motion import pose_action
from mgwarp.tasks.sim.scene import TABLE_TOP

SIDES = ("left", "right")
SPREAD = 0.1  # handle axes at +-SPREAD along the faucet's y axis
BASE_HALF = (0.05, 0.15, 0.01)
POST_HALF = (0.012, 0.012, 0.03)
BAR_HALF = (0.045, 0.009, 0.01)
POST_GAP = 0.006  # between the post top and the bar's bottom face (the bar rides on its joint)
TURN_RANGE = math.radians(100.0)
TURNED = math.radians(60.0)
CLOSED = math.radians(15.0)
METAL = (0.72, 0.74, 0.78)
DARK = (0.35, 0.36, 0.4)
HANDLE_COLORS = {"left": (0.8, 0.15, 0.12), "right": (0.15, 0.3, 0.85)}  # hot and cold caps (fixed, not a variation)


class TurnTap(Task):
    name = "turn_tap"
    variation_count = len(SIDES)

    def instruction(self, variation: int) -> str:
        return f"turn {SIDES[self.check_variation(variation)]} tap"

    def build(self, env, scene, variation, rng):
        import warp as wp

        c = np.array([rng.uniform(0.1, 0.25), rng.uniform(-0.15, 0.15)])
        yaw = rng.uniform(-0.4, 0.4)
        q = yaw_quat(yaw)
        o, R, w = yawed_frame((c[0], c[1], TABLE_TOP), yaw)
        scene.add_static_box("tap_base", w((0, 0, BASE_HALF[2])), q, BASE_HALF, DARK)
        z_post = 2 * BASE_HALF[2] + POST_HALF[2]
        bar_z = 2 * BASE_HALF[2] + 2 * POST_HALF[2] + POST_GAP + BAR_HALF[2]
        # The column and spout stay below the bar's top so the palm (20 cm long) clears them while it turns a handle.
        col_top = bar_z + BAR_HALF[2]
        col_half = (col_top - 2 * BASE_HALF[2]) / 2
        scene.add_static_box("tap_column", w((0, 0, 2 * BASE_HALF[2] + col_half)), q, (0.018, 0.018, col_half), METAL)
        scene.add_static_box("tap_spout", w((-0.045, 0, col_top - 0.01)), q, (0.045, 0.011, 0.01), METAL)
        b = scene.builder
        axes = {}
        for side, sy in (("left", 1.0), ("right", -1.0)):
            scene.add_static_box(f"tap_post_{side}", w((0, sy * SPREAD, z_post)), q, POST_HALF, METAL)
            p = w((0, sy * SPREAD, bar_z))
            link = scene.add_link(f"tap_{side}", p, q)
            scene.add_box(link, f"tap_{side}_bar", (0, 0, 0), None, BAR_HALF, METAL, density=800.0)
            scene.add_box(
                link,
                f"tap_{side}_cap",
                (0, 0, BAR_HALF[2] + 0.003),
                None,
                (0.01, 0.006, 0.003),
                HANDLE_COLORS[side],
                density=800.0,
                collides=False,
            )
            # Positive joint angle = the opening direction: counter-clockwise (left) or clockwise (right) seen from above.
            j = b.add_joint_revolute(
                -1,
                link,
                parent_xform=wp.transform(wp.vec3(*p), wp.quat(*q)),
                axis=(0.0, 0.0, sy),
                limit_lower=0.0,
                limit_upper=TURN_RANGE,
                damping=0.05,
                armature=0.002,
                label=f"tap_{side}",
            )
            b.add_articulation([j], label=f"tap_{side}")
            scene.joints[f"tap_{side}"] = j
            axes[side] = p
        env.handles.update(side=SIDES[variation], axes=axes, yaw=yaw)

    def expert(self, env):
        side = env.handles["side"]
        sign = 1.0 if side == "left" else -1.0
        p = env.handles["axes"][side]
        yaw = env.handles["yaw"] + sign * env.joint_position(f"tap_{side}")  # the bar's heading now
        grip = p + (0, 0, BAR_HALF[2] - 0.002)  # fingertips 3 mm above the post
        q = down_quat(yaw)
        # One move to the grasp, collisions checked: the motion layer lifts over and comes straight down onto the bar when the
        # direct path is blocked (a separate approach pose above the bar was one more keyframe); the fingers close on arrival.
        yield pose_action(grip, q, False, False)
        turned = down_quat(yaw + sign * math.pi / 2)
        yield pose_action(grip, turned, False, True)  # as in RLBench, the demonstration ends holding the turned handle

    def success(self, env):
        side = env.handles["side"]
        other = SIDES[1 - SIDES.index(side)]
        return bool(env.joint_position(f"tap_{side}") > TURNED and env.joint_position(f"tap_{other}") < CLOSED)

    def debug(self, env):
        return {s: round(math.degrees(env.joint_position(f"tap_{s}")), 1) for s in SIDES}
