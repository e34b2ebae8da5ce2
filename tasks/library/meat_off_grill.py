"""meat off grill (2 categories: chicken/steak; "take the _ off the grill"): a chicken drumstick and a steak lie on a grill;
pick the named one and put it down on the table beside the grill (on its side of the grill).

Success (strict): the named item rests on the table (its bottom within 1 cm of the table top, at rest) outside the grill's
footprint, the gripper has let go of it, and the other item is still on the grill.
"""

from __future__ import annotations

import math

import numpy as np

from mgwarp.tasks.sim.base import Task
from mgwarp.geometry import down_quat, yaw_quat, yawed_frame
from mgwarp.tasks.sim.motion import held_bodies, pose_action
from .parts import add_compound, carry_yaw, grasp_yaw, quat_yaw
from mgwarp.tasks.sim.scene import TABLE_TOP

ITEMS = ("chicken", "steak")
GRILL_HALF = (0.1, 0.16, 0.04)  # body; the grate sits on top
GRATE_HALF = 0.004
GRILL_TOP = TABLE_TOP + 2 * GRILL_HALF[2] + 2 * GRATE_HALF
GRILL_COLOR = (0.12, 0.12, 0.13)
BAR_COLOR = (0.45, 0.45, 0.47)
# Each item's parts (label, local position, half extents, colour), its mass and its half height (body origin = grasp centre).
CHICKEN_COLOR = (0.78, 0.52, 0.24)
BONE_COLOR = (0.93, 0.9, 0.82)
STEAK_COLOR = (0.55, 0.16, 0.12)
PARTS = {
    "chicken": [
        ("chicken_meat", (0, 0, 0), (0.027, 0.02, 0.016), CHICKEN_COLOR),
        ("chicken_bone", (0.045, 0, -0.004), (0.018, 0.007, 0.007), BONE_COLOR),
        ("chicken_knuckle", (0.066, 0, -0.004), (0.006, 0.011, 0.009), BONE_COLOR),
    ],
    "steak": [
        ("steak_meat", (0, 0, 0), (0.045, 0.027, 0.01), STEAK_COLOR),
        ("steak_fat", (0, 0.0285, 0), (0.04, 0.0015, 0.008), (0.95, 0.88, 0.8)),
    ],
}
HALF_Z = {"chicken": 0.016, "steak": 0.01}
MASS = {"chicken": 0.06, "steak": 0.08}
# Fingertips above the item's bottom face (the grate, at a fixed height). A decoded grasp height is a 1 cm voxel's centre,
# which puts the fingertips either on the grate or 1 cm above it: 1 cm above, the steak (2 cm thick) slipped out of the
# fingers on the lift (seed 7001 with 8 mm). 4 mm decodes to on the grate and stays 4 mm clear of the rounding edge.
FINGERTIP_CLEARANCE = 0.004


class MeatOffGrill(Task):
    name = "meat_off_grill"
    variation_count = len(ITEMS)

    def instruction(self, variation: int) -> str:
        return f"take the {ITEMS[self.check_variation(variation)]} off the grill"

    def build(self, env, scene, variation, rng):
        c = np.array([rng.uniform(0.18, 0.3), rng.uniform(-0.15, 0.15)])
        yaw = rng.uniform(-0.3, 0.3)
        q = yaw_quat(yaw)
        o, R, w = yawed_frame((c[0], c[1], TABLE_TOP), yaw)
        scene.add_static_box("grill_body", w((0, 0, GRILL_HALF[2])), q, GRILL_HALF, GRILL_COLOR)
        scene.add_static_box(
            "grill_grate",
            w((0, 0, 2 * GRILL_HALF[2] + GRATE_HALF)),
            q,
            (GRILL_HALF[0] - 0.005, GRILL_HALF[1] - 0.005, GRATE_HALF),
            (0.2, 0.2, 0.21),
        )
        for k in range(-5, 6):  # grate bars (visual)
            scene.add_static_box(
                f"grill_bar{k + 5}",
                w((k * 0.017, 0, GRILL_TOP - TABLE_TOP + 0.0005)),
                q,
                (0.003, GRILL_HALF[1] - 0.01, 0.0005),
                BAR_COLOR,
                collides=False,
            )
        # The two items side by side along the grill's y axis, in random order, with a little jitter.
        order = rng.permutation(2)
        for slot, k in enumerate(order):
            item = ITEMS[k]
            sy = (-1.0, 1.0)[slot]
            local = (rng.uniform(-0.03, 0.02), sy * rng.uniform(0.07, 0.09), GRILL_TOP - TABLE_TOP + HALF_Z[item])
            iy = yaw + rng.uniform(-0.4, 0.4)
            add_compound(scene, f"obj_{item}", w(local), yaw_quat(iy), PARTS[item], MASS[item], mu=0.8)
        env.handles.update(item=ITEMS[variation], grill=(o, R), yaw=yaw)

    def expert(self, env):
        item = env.handles["item"]
        o, R = env.handles["grill"]
        p = env.body_pose(f"obj_{item}")
        yaw = grasp_yaw(quat_yaw(p[3:]), env.handles["yaw"])
        q = down_quat(yaw)
        grip = p[:3] + (0, 0, FINGERTIP_CLEARANCE - HALF_Z[item] + 0.015)
        yield pose_action(grip + (0, 0, 0.08), q, True, False)
        yield pose_action(grip, q, False, True)
        # Put it down on the table beside the grill, on the side it lay on (in view of the front camera).
        local = R.T @ (p[:3] - o)
        dest = o + R @ np.array([local[0], math.copysign(GRILL_HALF[1] + 0.08, local[1]), 0.0])
        dest[2] = TABLE_TOP + HALF_Z[item] + 0.003
        yaw = carry_yaw(dest[:2] - p[:2], yaw)  # carry along the gripper's x axis (see parts.carry_yaw)
        q = down_quat(yaw)
        yield pose_action(grip + (0, 0, 0.1), q, False, True)
        tip, now = env.tip_pose(), env.body_pose(f"obj_{item}")
        place = dest + (tip[:3] - now[:3])
        yield pose_action(place + (0, 0, 0.06), q, False, False)
        yield pose_action(place, q, True, True)  # the fingers open on arrival
        # The retreat gives the item time to settle: decoded, the release height is a voxel centre and the item can fall
        # 8 mm (the grate-to-table height is 8.8 cm: grasp and release heights, both voxel centres, differ by whole cm).
        yield pose_action(place + (0, 0, 0.08), q, True, True)

    def _on_table_off_grill(self, env, item) -> bool:
        o, R = env.handles["grill"]
        p = env.body_pose(f"obj_{item}")
        local = R.T @ (p[:3] - o)
        off = abs(local[0]) > GRILL_HALF[0] + 0.01 or abs(local[1]) > GRILL_HALF[1] + 0.01
        low = p[2] < TABLE_TOP + HALF_Z[item] + 0.01
        still = float(np.linalg.norm(env.sim.body_qd()[env.scene.bodies[f"obj_{item}"]])) < 0.05
        return bool(off and low and still)

    def success(self, env):
        item = env.handles["item"]
        other = ITEMS[1 - ITEMS.index(item)]
        body = env.scene.bodies[f"obj_{item}"]
        on_grill = env.body_pose(f"obj_{other}")[2] > GRILL_TOP
        return bool(self._on_table_off_grill(env, item) and on_grill and env.open and body not in held_bodies(env.sim, env.robot))

    def debug(self, env):
        o, R = env.handles["grill"]
        return {i: np.round(R.T @ (env.body_pose(f"obj_{i}")[:3] - o), 3).tolist() for i in ITEMS}
