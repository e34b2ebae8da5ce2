"""close jar (20 colours; "close the _ jar"): two open jars of different colours and one lid on the table; pick the lid,
seat it on the named jar and screw it a quarter turn (wrist rotation).

The jar is a square glass of box walls (heavy, free on the table); the lid is a square plate with a plug underneath that
drops into the jar's mouth (the plug's diagonal is smaller than the mouth, so a seated lid can turn). There are no
threads: "screwing" is the lid turned clockwise while seated. Success (strict, physical): the lid is seated on the named
jar (plug in the mouth: centres within 8 mm, plate resting on the rim within 3 mm, tilt under 8 degrees), it was turned
at least 60 degrees clockwise while seated, and the gripper has let go of it.
"""

from __future__ import annotations

import math

import numpy as np

from . import palette
from .base import Task
from .geometry import down_quat, yaw_quat
from .layout import place_apart
from .motion import held_bodies, pose_action
from .parts import add_compound, carry_yaw, grasp_yaw, quat_yaw, tilt, wrap
from .scene import TABLE_TOP

JAR_HALF = 0.026  # outer half width
JAR_WALL = 0.005
JAR_H = 0.07
JAR_MASS = 0.5
LID_PLATE = (0.032, 0.032, 0.009)
LID_PLUG = (0.014, 0.014, 0.007)  # diagonal 19.8 mm < mouth half width 21 mm: turns freely in the mouth
LID_MASS = 0.04
LID_COLOR = (0.3, 0.22, 0.15)
SEAT_XY = 0.008
SEAT_Z = 0.003
SEAT_TILT = math.radians(8.0)
TURN_NEEDED = math.radians(60.0)
GRASP_ABOVE = 0.004  # tip frame above the lid plate's top face (fingertips 3 mm above its bottom face)


def _jar_parts(color):
    h, w, H = JAR_HALF, JAR_WALL, JAR_H / 2
    return [
        ("jar_wall_xp", (h - w / 2, 0, 0), (w / 2, h, H), color),
        ("jar_wall_xn", (-h + w / 2, 0, 0), (w / 2, h, H), color),
        ("jar_wall_yp", (0, h - w / 2, 0), (h - w, w / 2, H), color),
        ("jar_wall_yn", (0, -h + w / 2, 0), (h - w, w / 2, H), color),
        ("jar_bottom", (0, 0, -H + 0.003), (h - w, h - w, 0.003), color),
    ]


class CloseJar(Task):
    name = "close_jar"
    variation_count = len(palette.COLOR_NAMES)

    def instruction(self, variation: int) -> str:
        return f"close the {palette.COLOR_NAMES[self.check_variation(variation)]} jar"

    def build(self, env, scene, variation, rng):
        color = palette.COLOR_NAMES[variation]
        other = str(rng.choice([c for c in palette.COLOR_NAMES if c != color]))
        xy = place_apart(rng, 3, (0.0, 0.3), (-0.25, 0.25), 0.15)
        names = []
        for i, c in enumerate((color, other)):
            name = f"jar_{i}"
            parts = [(f"{name}_{p[0][4:]}",) + p[1:] for p in _jar_parts(palette.color(c))]
            add_compound(scene, name, (xy[i][0], xy[i][1], TABLE_TOP + JAR_H / 2), yaw_quat(rng.uniform(-math.pi / 4, math.pi / 4)),
                         parts, JAR_MASS, mu=0.8)
            names.append(name)
        lid_z = TABLE_TOP + 2 * LID_PLUG[2] + LID_PLATE[2]
        add_compound(scene, "obj_lid", (xy[2][0], xy[2][1], lid_z), yaw_quat(rng.uniform(-math.pi / 4, math.pi / 4)), [
            ("lid_plate", (0, 0, 0), LID_PLATE, LID_COLOR),
            ("lid_plug", (0, 0, -LID_PLATE[2] - LID_PLUG[2]), LID_PLUG, LID_COLOR),
        ], LID_MASS, mu=0.8)
        env.handles.update(target="jar_0", distractor="jar_1", color=color, other=other, turn=0.0, last_yaw=None)

    # ------------------------------------------------------------------------------------------- seated / turned
    def _seated(self, env, jar: str) -> bool:
        lid = env.body_pose("obj_lid")
        j = env.body_pose(jar)
        rim = j[2] + JAR_H / 2
        return bool(
            np.linalg.norm(lid[:2] - j[:2]) < SEAT_XY and abs(lid[2] - (rim + LID_PLATE[2])) < SEAT_Z and tilt(lid[3:]) < SEAT_TILT
            and tilt(j[3:]) < SEAT_TILT
        )

    def on_frame(self, env):
        h = env.handles
        jar = env.body_pose(h["target"])
        rel = wrap(quat_yaw(env.body_pose("obj_lid")[3:]) - quat_yaw(jar[3:]))
        if self._seated(env, h["target"]):
            if h["last_yaw"] is not None:
                h["turn"] += wrap(rel - h["last_yaw"])
            h["last_yaw"] = rel
        else:
            h["last_yaw"] = None

    # ------------------------------------------------------------------------------------------- expert
    def expert(self, env):
        lid = env.body_pose("obj_lid")
        yaw = grasp_yaw(quat_yaw(lid[3:]))
        q = down_quat(yaw)
        grasp = lid[:3] + (0, 0, LID_PLATE[2] + GRASP_ABOVE)
        yield pose_action(grasp + (0, 0, 0.08), q, True, False)
        yield pose_action(grasp, q, False, True)
        # Lift and turn the wrist so the carry runs along the gripper's x axis: the two fingers are independent joints, so a
        # carry along the opening axis lets the squeezed lid drift between them.
        jar = env.body_pose(env.handles["target"])
        yaw = carry_yaw(jar[:2] - lid[:2], yaw)
        q = down_quat(yaw)
        yield pose_action(grasp + (0, 0, 0.1), q, False, True)
        # Where the lid sits in the hand now (the grasp centres it between the pads, not along them).
        tip, lid = env.tip_pose(), env.body_pose("obj_lid")
        offset = tip[:3] - lid[:3]
        seat = np.array([jar[0], jar[1], jar[2] + JAR_H / 2 + LID_PLATE[2] + 0.0015]) + offset
        yield pose_action(seat + (0, 0, 0.05), q, False, False)
        yield pose_action(seat, q, False, True)
        turned = down_quat(yaw - math.pi / 2)  # a clockwise quarter turn seen from above
        # The turn (the lid stays seated: the seat above is its own stop) lets go on arrival; the gripper acts while the arm
        # settles, so turn and release are one keyframe, not a stop and then a release at the same pose.
        yield pose_action(seat, turned, True, True)
        yield pose_action(seat + (0, 0, 0.08), turned, True, True)

    def success(self, env):
        h = env.handles
        held = env.scene.bodies["obj_lid"] in held_bodies(env.sim, env.robot)
        return bool(self._seated(env, h["target"]) and h["turn"] <= -TURN_NEEDED and env.open and not held)
