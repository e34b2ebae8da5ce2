"""Articulated furniture shared by tasks: a cabinet with three prismatic drawers (open_drawer, put_in_drawer)."""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from mgwarp.tasks.sim import palette
from mgwarp.geometry import quat_mul, yaw_matrix, yaw_quat
from mgwarp.tasks.sim.scene import TABLE_TOP

DRAWER_NAMES = ("bottom", "middle", "top")
CAB_W, CAB_D = 0.26, 0.26  # width (y'), depth (x')
PLATE = 0.015
DRAWER_H = 0.11
DRAWER_TRAVEL = 0.2
HANDLE_OUT = 0.035  # bar centre in front of the drawer face
HANDLE_HALF = (0.008, 0.008, 0.03)


def drawer_centre_z(k: int) -> float:
    return TABLE_TOP + PLATE + DRAWER_H * (k + 0.5) + PLATE * k


def add_cabinet(scene, centre_xy, yaw: float, color=palette.CABINET, drawer_color=(0.7, 0.58, 0.45)):
    """A cabinet facing +x' (x' = the yaw-rotated x axis): carcass fixed to the world, drawers on prismatic joints.

    Returns {"carcass": body, "drawers": [body ...], "joints": [joint ...], "frame": (origin, R)} bottom to top.
    """
    b = scene.builder
    q = yaw_quat(yaw)
    R = yaw_matrix(yaw)
    origin = np.array([centre_xy[0], centre_xy[1], TABLE_TOP])
    H = 3 * DRAWER_H + 4 * PLATE
    carcass = scene.add_link("cabinet", origin, q)
    joints = [b.add_joint_fixed(-1, carcass, parent_xform=wp.transform(wp.vec3(*origin), wp.quat(*q)), label="cabinet_fixed")]
    hw, hd = CAB_W / 2, CAB_D / 2
    add = lambda name, p, h: scene.add_box(carcass, name, p, None, h, color)
    add("cab_side_l", (0, hw - PLATE / 2, H / 2), (hd, PLATE / 2, H / 2))
    add("cab_side_r", (0, -hw + PLATE / 2, H / 2), (hd, PLATE / 2, H / 2))
    add("cab_back", (-hd + PLATE / 2, 0, H / 2), (PLATE / 2, hw - PLATE, H / 2))
    for k in range(4):  # bottom plate, two shelves, top plate
        z = PLATE / 2 + k * (DRAWER_H + PLATE)
        add(f"cab_plate{k}", (0, 0, z), (hd, hw - PLATE, PLATE / 2))
    drawers, djoints = [], []
    iw = hw - PLATE - 0.004  # drawer half width inside the carcass
    idp = hd - PLATE / 2 - 0.004
    for k, name in enumerate(DRAWER_NAMES):
        zc = drawer_centre_z(k) - TABLE_TOP
        local = np.array([PLATE / 2, 0.0, zc])
        d = scene.add_link(f"drawer_{name}", origin + R @ local, q)
        h = DRAWER_H / 2 - 0.004
        scene.add_box(d, f"drawer_{name}_front", (idp - 0.006, 0, 0), None, (0.006, iw, h), drawer_color)
        scene.add_box(d, f"drawer_{name}_floor", (0, 0, -h + 0.004), None, (idp, iw, 0.004), drawer_color)
        scene.add_box(d, f"drawer_{name}_back", (-idp + 0.005, 0, -0.01), None, (0.005, iw, h - 0.01), drawer_color)
        scene.add_box(d, f"drawer_{name}_side_l", (0, iw - 0.005, -0.01), None, (idp, 0.005, h - 0.01), drawer_color)
        scene.add_box(d, f"drawer_{name}_side_r", (0, -iw + 0.005, -0.01), None, (idp, 0.005, h - 0.01), drawer_color)
        hx = idp + HANDLE_OUT
        scene.add_box(d, f"drawer_{name}_handle", (hx, 0, 0), None, HANDLE_HALF, (0.2, 0.2, 0.22))
        for sz in (1, -1):
            scene.add_box(
                d,
                f"drawer_{name}_standoff{sz}",
                (idp + HANDLE_OUT / 2, 0, sz * 0.024),
                None,
                (HANDLE_OUT / 2 - 0.003, 0.005, 0.005),
                (0.2, 0.2, 0.22),
            )
        j = b.add_joint_prismatic(
            carcass,
            d,
            parent_xform=wp.transform(wp.vec3(*local), wp.quat_identity()),
            axis=(1.0, 0.0, 0.0),
            limit_lower=0.0,
            limit_upper=DRAWER_TRAVEL,
            damping=3.0,
            armature=0.01,
            label=f"drawer_{name}",
        )
        scene.joints[f"drawer_{name}"] = j
        drawers.append(d)
        djoints.append(j)
        joints.append(j)
    b.add_articulation(joints, label="cabinet")
    return {"carcass": carcass, "drawers": drawers, "joints": djoints, "origin": origin, "R": R, "yaw": yaw}


def handle_position(cab, k: int, opened: float = 0.0) -> np.ndarray:
    """World position of drawer k's handle bar centre with the drawer pulled out by ``opened`` metres."""
    idp = CAB_D / 2 - PLATE / 2 - 0.004
    local = np.array([PLATE / 2 + idp + HANDLE_OUT + opened, 0.0, drawer_centre_z(k) - TABLE_TOP])
    return cab["origin"] + cab["R"] @ local


def facing_quat(yaw: float) -> np.ndarray:
    """Gripper approaching horizontally along -x' (into the cabinet), fingers along y'."""
    from mgwarp.geometry import Q_DOWN, quat_from_axis_angle

    return quat_mul(yaw_quat(yaw), quat_mul(quat_from_axis_angle((0, 1, 0), math.pi / 2), Q_DOWN))
