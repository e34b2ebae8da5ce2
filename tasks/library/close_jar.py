"""close jar (20 colours; "close the _ jar"): two open jars of different colours and one lid on the table; pick the lid,
seat it on the named jar and screw it a quarter turn (wrist rotation).

The jar is a square glass of box walls (heavy, free on the table); the lid is a square plate with a plug underneath that
drops into the jar's mouth (the plug's diagonal is smaller than the mouth, so a seated lid can turn) and a knob on top
(a bar) that the gripper holds. There are no threads: "screwing" is the lid turned clockwise while its plug is in the mouth.
Success (strict, physical): the lid is seated on the named jar (plug in the mouth, within its 15 mm capture range of the
jar's axis; plate resting on the rim within 3 mm; tilt under 8 degrees), it was turned at least 60 degrees clockwise
with the plug in the mouth, and the gripper has let go of it (open, both fingers clear of the knob).
"""

from __future__ import annotations

import math

import numpy as np

from mgwarp.tasks.sim import palette
from mgwarp.tasks.sim.base import Task
from mgwarp.geometry import down_quat, yaw_quat
from .layout import place_apart
from mgwarp.tasks.sim.motion import pose_action
from .parts import add_compound, carry_yaw, quat_yaw, tilt, wrap
from mgwarp.tasks.sim.scene import TABLE_TOP

JAR_HALF = 0.028  # outer half width
JAR_WALL = 0.005
JAR_H = 0.07
JAR_MASS = 0.5
MOUTH = JAR_HALF - JAR_WALL  # half width of the opening, 23 mm
# The lid's body origin is the centre of the plate's top face (so a lid in the hand counts as held: tasks.motion.held_bodies).
LID_PLATE = (0.034, 0.034, 0.005)
# Plug: its 14 mm half diagonal turns freely in the 23 mm mouth while its centre is within 9 mm of the jar's axis, and it
# drops into the mouth from up to 13 mm off (the seat's capture range: a decoded target is up to 7 mm off horizontally, and
# the grasp another 7 mm along the pads).
LID_PLUG = (0.010, 0.010, 0.009)
# Knob: the grasp, a bar across the plate. The fingers are separate joints whose squeeze saturates (60 N) on anything wider
# than 15 mm; then nothing centres a load between them and the lid slid 1-1.5 cm in the hand (the plate grasp before this).
# On a 12 mm bar the squeeze stays below the limit, so the two fingers' springs centre it; its length along the pads keeps
# the hanging lid from swinging about the squeeze axis (a square 12 mm knob let it).
LID_KNOB = (0.016, 0.006, 0.011)
LID_MASS = 0.04
LID_COLOR = (0.3, 0.22, 0.15)
REST_Z = 2 * LID_PLUG[2] + 2 * LID_PLATE[2]  # the origin's height above the surface the plug stands on
SEAT_XY = MOUTH - LID_PLUG[0] + 0.002  # plug centre within the mouth's capture range of the jar's axis
SEAT_Z = 0.003
SEAT_TILT = math.radians(8.0)
# A hanging lid tilts up to ~15 degrees in the fingers when the carry stops (it pivots on the knob); its plug is still in
# the mouth and it turns, then lies flat once released (the seat's tilt stays under SEAT_TILT).
ENGAGED_TILT = math.radians(20.0)
TURN_NEEDED = math.radians(60.0)
GRASP_ABOVE = 0.005  # fingertips above the plate (a decoded target 5 mm lower still clears it; a tilting lid meets them)
FINGERTIP = 0.015  # fingertips below the tip frame (tasks.robot: FINGER_Z + FINGER_HALF[2])
# The lid is lowered to this far above its resting height (plug engaged in the mouth), then turned coming down to the rim:
# turned pressed onto the rim (a decoded target lower than the expert's), the rim's friction turned the jar with the lid.
# The turn counts while the plug is engaged (see _engaged).
TURN_ABOVE = 0.006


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
            add_compound(
                scene,
                name,
                (xy[i][0], xy[i][1], TABLE_TOP + JAR_H / 2),
                yaw_quat(rng.uniform(-math.pi / 4, math.pi / 4)),
                parts,
                JAR_MASS,
                mu=0.8,
            )
            names.append(name)
        lid_z = TABLE_TOP + REST_Z
        add_compound(
            scene,
            "obj_lid",
            (xy[2][0], xy[2][1], lid_z),
            yaw_quat(rng.uniform(-math.pi / 4, math.pi / 4)),
            [
                ("lid_plate", (0, 0, -LID_PLATE[2]), LID_PLATE, LID_COLOR),
                ("lid_plug", (0, 0, -2 * LID_PLATE[2] - LID_PLUG[2]), LID_PLUG, LID_COLOR),
                ("lid_knob", (0, 0, LID_KNOB[2]), LID_KNOB, LID_COLOR),
            ],
            LID_MASS,
            mu=0.8,
        )
        env.handles.update(target="jar_0", distractor="jar_1", color=color, other=other, turn=0.0, last_yaw=None)

    # ------------------------------------------------------------------------------------------- seated / turned
    def _engaged(self, env, jar: str) -> bool:
        """The plug in the jar's mouth (within its capture range, its bottom below the rim, the plate not below it), both
        upright: the lid can be screwed. Held a few mm above the rim counts (the expert turns it so, see TURN_ABOVE)."""
        lid = env.body_pose("obj_lid")
        j = env.body_pose(jar)
        rim = j[2] + JAR_H / 2
        seated = rim + 2 * LID_PLATE[2]
        return bool(
            np.linalg.norm(lid[:2] - j[:2]) < SEAT_XY
            and seated - SEAT_Z < lid[2] < seated + 2 * LID_PLUG[2] - 0.004
            and tilt(lid[3:]) < ENGAGED_TILT
            and tilt(j[3:]) < SEAT_TILT
        )

    def _seated(self, env, jar: str) -> bool:
        """Engaged and resting: the plate on the rim."""
        lid = env.body_pose("obj_lid")
        rim = env.body_pose(jar)[2] + JAR_H / 2
        return self._engaged(env, jar) and abs(lid[2] - (rim + 2 * LID_PLATE[2])) < SEAT_Z and tilt(lid[3:]) < SEAT_TILT

    def on_frame(self, env):
        h = env.handles
        jar = env.body_pose(h["target"])
        rel = wrap(quat_yaw(env.body_pose("obj_lid")[3:]) - quat_yaw(jar[3:]))
        if self._engaged(env, h["target"]):
            if h["last_yaw"] is not None:
                h["turn"] += wrap(rel - h["last_yaw"])
            h["last_yaw"] = rel
        else:
            h["last_yaw"] = None

    # ------------------------------------------------------------------------------------------- expert
    def expert(self, env):
        lid = env.body_pose("obj_lid")
        yaw = quat_yaw(lid[3:])
        yaw += math.pi * round(-yaw / math.pi)  # the fingers close across the bar (its local y)
        q = down_quat(yaw)
        grasp = lid[:3] + (0, 0, GRASP_ABOVE + FINGERTIP)  # on the knob's centre, the pads' lower 17 mm on it
        yield pose_action(grasp + (0, 0, 0.08), q, True, False)
        yield pose_action(grasp, q, False, True)
        # Lift and turn the wrist so the carry runs along the gripper's x axis: a hanging lid pivots on the knob, and a load
        # across the pads (along y) rolled it out of them; along x its plate comes to rest on a fingertip within ~10 degrees.
        jar = env.body_pose(env.handles["target"])
        yaw = carry_yaw(jar[:2] - lid[:2], yaw)
        q = down_quat(yaw)
        yield pose_action(grasp + (0, 0, 0.1), q, False, True)
        # Where the lid sits in the hand (the knob is centred between the pads, not along them), measured again above the jar
        # (the lid tilts a little in the fingers when the carry stops).
        for last in (False, True):
            tip, lid = env.tip_pose(), env.body_pose("obj_lid")
            seat = np.array([jar[0], jar[1], jar[2] + JAR_H / 2 + 2 * LID_PLATE[2] + TURN_ABOVE]) + tip[:3] - lid[:3]
            yield pose_action(seat, q, False, True) if last else pose_action(seat + (0, 0, 0.05), q, False, False)
        turned = down_quat(yaw - math.pi / 2)  # a clockwise quarter turn seen from above
        # The turn comes down onto the rim as it goes (the lid touches it only at the end), so the release on arrival (the
        # gripper acts while the arm settles: one keyframe) does not drop it: a lid let go 6 mm up bounced, met the opening
        # fingertips and spun back 60 degrees.
        yield pose_action(seat - (0, 0, TURN_ABOVE), turned, True, True)

    def success(self, env):
        h = env.handles
        # Let go: the gripper open and both fingers clear of the knob (as RLBench's NothingGrasped; no retreat needed).
        released = env.open and bool(np.all(env.robot.finger_positions(env.sim) > LID_KNOB[0] + 0.01))
        return bool(self._seated(env, h["target"]) and h["turn"] <= -TURN_NEEDED and released)
