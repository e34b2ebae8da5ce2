"""sweep to dustpan (2 sizes: short/tall; "sweep dirt to the _ dustpan"): a broom standing on the table, five dirt
particles, and two dustpans (a short one and a tall one with an upright handle) on either side of the dirt; grasp the
broom by its handle and sweep all the dirt into the named dustpan.

A dustpan is a three-walled bin, open towards the dirt, its floor flush with the table (a visual plate), so swept dirt
slides in. Success: every dirt particle lies inside the named dustpan (between its side walls, past its mouth, before
its back wall) on its floor or on another particle. The demonstration ends with the sweep, holding the broom (as RLBench's does).
"""

from __future__ import annotations

import math

import numpy as np

from mgwarp.tasks.sim.base import Task
from mgwarp.geometry import down_quat, yaw_quat
from .layout import place_apart, rot2
from mgwarp.tasks.sim.motion import pose_action
from .parts import add_compound, grasp_yaw, quat_yaw
from mgwarp.tasks.sim.scene import TABLE_TOP

SIZES = ("short", "tall")
NUM_DIRT = 5
DIRT_HALF = 0.008
DIRT_COLOR = (0.22, 0.16, 0.1)
DIRT_MASS = 0.01
CLUSTER = (0.03, 0.045)  # dirt within +- these of the cluster centre (x: across the sweep, y: along it)
HEAD_HALF = (0.015, 0.085, 0.0125)  # bristle block: x across the sweep, y along its width
HANDLE_HALF = (0.02, 0.008, 0.06)  # a short flat handle: the broom creeps a few degrees in the grasp while it moves
HEAD_COLOR = (0.85, 0.7, 0.3)
HANDLE_COLOR = (0.45, 0.3, 0.15)
GRASP_BELOW_TOP = 0.03  # tip frame below the handle's top (the broom body's origin)
PAN_IN = (0.05, 0.1)  # inner half depth (along the sweep) and half width
PAN_WALL = 0.008
PAN_WALL_H = 0.04
PAN_COLOR = {"short": (0.3, 0.45, 0.35), "tall": (0.3, 0.45, 0.35)}
HOVER = 0.004  # broom head above the table while sweeping
PAN_SIDE = 0.27  # dustpan centres at the cluster centre +- this along world y


class SweepToDustpan(Task):
    name = "sweep_to_dustpan"
    variation_count = len(SIZES)

    def instruction(self, variation: int) -> str:
        return f"sweep dirt to the {SIZES[self.check_variation(variation)]} dustpan"

    def build(self, env, scene, variation, rng):
        c = np.array([rng.uniform(0.2, 0.3), rng.uniform(-0.05, 0.05)])
        for i, p in enumerate(
            place_apart(
                rng, NUM_DIRT, (c[0] - CLUSTER[0], c[0] + CLUSTER[0]), (c[1] - CLUSTER[1], c[1] + CLUSTER[1]), 3.2 * DIRT_HALF
            )
        ):
            self._add_dirt(
                scene, f"obj_dirt{i}", (p[0], p[1], TABLE_TOP + DIRT_HALF), yaw_quat(rng.uniform(-math.pi / 4, math.pi / 4))
            )
        # Dustpans on both sides of the dirt (which size on which side is random), mouths facing the dirt.
        order = rng.permutation(2)
        pans = {}
        for slot, k in enumerate(order):
            size = SIZES[k]
            side = (1.0, -1.0)[slot]
            yaw = math.atan2(side, 0.0) + rng.uniform(-0.12, 0.12)  # the pan's x axis points from its mouth to its back wall
            centre = c + PAN_SIDE * np.array([math.cos(yaw), math.sin(yaw)])  # facing the dirt
            self._add_pan(scene, size, centre, yaw)
            pans[size] = (centre, yaw)
        # The broom stands in front of the dirt (towards the robot), its head across the x axis.
        bp = np.array([c[0] - 0.16, c[1] + rng.uniform(-0.03, 0.03)])
        byaw = math.pi / 2 + rng.uniform(-0.3, 0.3)  # head thickness (local x) roughly along world y
        top = TABLE_TOP + 2 * HEAD_HALF[2] + 2 * HANDLE_HALF[2]
        add_compound(
            scene,
            "obj_broom",
            (bp[0], bp[1], top),
            yaw_quat(byaw),
            [
                ("broom_handle", (0, 0, -HANDLE_HALF[2]), HANDLE_HALF, HANDLE_COLOR),
                ("broom_head", (0, 0, -2 * HANDLE_HALF[2] - HEAD_HALF[2]), HEAD_HALF, HEAD_COLOR),
            ],
            0.12,
            mu=0.5,
        )
        env.handles.update(size=SIZES[variation], pans=pans, cluster=c)

    def _add_dirt(self, scene, name, pos, quat):
        """A dirt particle with MuJoCo's default (softer) contact: tiny stiff boxes hit at speed bounce away."""
        import warp as wp

        body = scene.builder.add_body(
            xform=wp.transform(wp.vec3(*[float(v) for v in pos]), wp.quat(*[float(v) for v in quat])), label=name
        )
        scene.add_box(
            body,
            name,
            (0, 0, 0),
            None,
            (DIRT_HALF,) * 3,
            DIRT_COLOR,
            density=DIRT_MASS / (2 * DIRT_HALF) ** 3,
            mu=0.5,
            stiff=False,
        )
        scene.bodies[name] = body

    def _add_pan(self, scene, size, centre, yaw):
        R = rot2(yaw)
        q = yaw_quat(yaw)
        w = lambda lx, ly, z: (centre[0] + (R @ (lx, ly))[0], centre[1] + (R @ (lx, ly))[1], TABLE_TOP + z)
        col = PAN_COLOR[size]
        d, hw, t = PAN_IN[0], PAN_IN[1], PAN_WALL
        scene.add_static_box(f"pan_{size}_floor", w(0, 0, 0.0008), q, (d, hw, 0.0008), col, collides=False)
        scene.add_static_box(f"pan_{size}_back", w(d + t / 2, 0, PAN_WALL_H / 2), q, (t / 2, hw + t, PAN_WALL_H / 2), col)
        for s in (1, -1):
            scene.add_static_box(
                f"pan_{size}_side{'lr'[s < 0]}", w(0, s * (hw + t / 2), PAN_WALL_H / 2), q, (d, t / 2, PAN_WALL_H / 2), col
            )
        if size == "tall":  # an upright handle at the back
            scene.add_static_box("pan_tall_post", w(d + t + 0.008, 0, 0.1), q, (0.008, 0.02, 0.1), (0.2, 0.2, 0.22))
        else:  # a short handle lying on the table behind it
            scene.add_static_box("pan_short_handle", w(d + t + 0.05, 0, 0.006), q, (0.05, 0.012, 0.006), (0.2, 0.2, 0.22))

    def _in_pan(self, env, p) -> bool:
        centre, yaw = env.handles["pans"][env.handles["size"]]
        local = rot2(yaw).T @ (np.asarray(p[:2]) - centre)
        return bool(
            abs(local[0]) < PAN_IN[0] and abs(local[1]) < PAN_IN[1] and p[2] < TABLE_TOP + 3 * DIRT_HALF + 0.004
        )  # on the floor (or a particle)

    def expert(self, env):
        b = env.body_pose("obj_broom")
        byaw = quat_yaw(b[3:])
        centre, pyaw = env.handles["pans"][env.handles["size"]]
        s = np.array([math.cos(pyaw), math.sin(pyaw)])  # sweep direction: into the pan
        # Grasp the handle with the gripper's x axis as close to the sweep direction as its square section allows.
        gyaw = grasp_yaw(byaw, pyaw)
        q = down_quat(gyaw)
        grip = b[:3] - (0, 0, GRASP_BELOW_TOP)
        yield pose_action(grip + (0, 0, 0.08), q, True, False)
        yield pose_action(grip, q, False, True)
        yield pose_action(grip + (0, 0, 0.05), q, False, True)
        # Turn the broom so its head lies across the sweep direction; place the head behind the dirt.
        tip, now = env.tip_pose(), env.body_pose("obj_broom")
        head_now = now[:3] - np.array([0, 0, 2 * HANDLE_HALF[2] + HEAD_HALF[2]])
        rel = gyaw - quat_yaw(now[3:])  # gripper yaw relative to the head's x axis (fixed while held)
        want = pyaw  # head x axis (its thickness) along the sweep
        want += math.pi * round((byaw - want) / math.pi)  # the head is symmetric: turn it the shorter way
        syaw = want + rel
        in_hand = rot2(quat_yaw(now[3:])).T @ (tip[:2] - head_now[:2])
        dz = tip[2] - head_now[2]
        c = env.handles["cluster"]
        reach = CLUSTER[0] * abs(s[0]) + CLUSTER[1] * abs(s[1])  # the dirt rectangle's half extent along s
        start_head = c - s * (reach + DIRT_HALF * 1.5 + HEAD_HALF[0] + 0.02)
        back_inner = centre + s * PAN_IN[0]
        end_head = back_inner - s * (0.04 + HEAD_HALF[0])
        z = TABLE_TOP + HOVER + HEAD_HALF[2] + dz
        qs = down_quat(syaw)
        at = lambda hxy: np.array([*(hxy + rot2(want) @ in_hand), z])
        yield pose_action(at(start_head) + (0, 0, 0.05), qs, False, True)
        yield pose_action(at(start_head), qs, False, True)
        yield pose_action(at(end_head), qs, False, True)

    def success(self, env):
        return all(self._in_pan(env, env.body_pose(f"obj_dirt{i}")[:3]) for i in range(NUM_DIRT))

    def debug(self, env):
        centre, yaw = env.handles["pans"][env.handles["size"]]
        return [np.round(rot2(yaw).T @ (env.body_pose(f"obj_dirt{i}")[:2] - centre), 3).tolist() for i in range(NUM_DIRT)]
