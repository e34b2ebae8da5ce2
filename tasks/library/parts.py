"""Compound bodies built from boxes (jar, lid, broom, meat, tap handles) for the tasks that handle them.

Only boxes, as everywhere in the scene, so the motion layer's collision checks see exactly what physics sees.
"""

from __future__ import annotations

import math

import numpy as np


def quat_yaw(quat) -> float:
    """Rotation about world z of an orientation (the heading of its x axis projected on the table)."""
    x, y, z, w = (float(v) for v in quat)
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def tilt(quat) -> float:
    """Angle (radians) between a body's z axis and world z."""
    x, y, z, w = (float(v) for v in quat)
    zz = 1 - 2 * (x * x + y * y)  # R[2, 2]
    return math.acos(max(-1.0, min(1.0, zz)))


def wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def grasp_yaw(yaw: float, around: float = 0.0) -> float:
    """The yaw congruent to ``yaw`` modulo 90 degrees nearest to ``around`` (square-sectioned parts)."""
    return around + (yaw - around + math.pi / 4) % (math.pi / 2) - math.pi / 4


def carry_yaw(direction, current: float) -> float:
    """Gripper yaw whose x axis (across the finger opening) is parallel to the horizontal ``direction``, nearest to ``current``.

    Carries and pushes along the gripper's x axis do not load the fingers along their opening axis (each finger is its
    own joint, so a squeezed object can drift between them under a load along that axis).
    """
    d = np.asarray(direction, np.float64)[:2]
    if np.linalg.norm(d) < 1e-9:
        return float(current)
    a = math.atan2(d[1], d[0])
    return a + math.pi * round((current - a) / math.pi)


def add_compound(scene, name: str, pos, quat, parts, mass: float, mu: float = 0.8) -> int:
    """A free rigid body of several boxes with uniform density so the whole weighs ``mass``.

    ``parts``: (label, local position, half extents, colour) per box. The body is registered as ``scene.bodies[name]``.
    """
    import warp as wp

    if mass <= 0:
        raise ValueError(f"add_compound {name}: expected a positive mass, got {mass}")
    if not parts:
        raise ValueError(f"add_compound {name}: expected at least one part")
    quat = np.array([0, 0, 0, 1.0]) if quat is None else np.asarray(quat, np.float64)
    body = scene.builder.add_body(
        xform=wp.transform(wp.vec3(*[float(v) for v in pos]), wp.quat(*[float(v) for v in quat])), label=name
    )
    volume = sum(float(np.prod(2 * np.asarray(h, np.float64))) for _, _, h, _ in parts)
    for label, p, h, c in parts:
        scene.add_box(body, label, p, None, h, c, density=mass / volume, mu=mu)
    scene.bodies[name] = body
    return body
