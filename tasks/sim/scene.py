"""Tabletop scenes in Newton: a table in the paper's workspace, coloured boxes, articulated furniture, and the physics stepper.

World frame (RLBench's): z up, metres. The table top is at ``TABLE_TOP`` and covers the paper's scene bounds
[-0.3, -0.5, 0.6, 0.7, 0.5, 1.6] in x and y; the front camera (mgwarp.kernels.camera) looks at it from +x.
Only box shapes are used, so the motion layer's collision checks (oriented boxes) see exactly what physics sees.

Physics: ``newton.solvers.SolverMuJoCo`` (on CPU the MuJoCo C library: ``use_mujoco_cpu=True``), elliptic friction cone,
impratio 10, 10 substeps per 0.05 s frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import warp as wp

from mgwarp.geometry import quat_mul, quat_to_matrix

from . import palette

wp.config.quiet = True  # no per-module compile chatter on the demo progress bar

TABLE_TOP = 0.752
SCENE_BOUNDS = (-0.3, -0.5, 0.6, 0.7, 0.5, 1.6)
FRAME_DT = 0.05  # one recorded frame (RLBench's 20 Hz)
SUBSTEPS = 10

_STATIC = -1
# MuJoCo contact softness: a 10 ms time constant (MuJoCo's default is 20 ms) so grasps do not sink into the pads.
_STIFF = {"mujoco:solref": (0.01, 1.0), "mujoco:solref_mode": 1}


@dataclass
class BoxShape:
    """A box as the motion layer sees it: the body it rides on (-1 static), its local pose and half extents."""

    body: int
    pos: np.ndarray
    quat: np.ndarray
    half: np.ndarray
    collides: bool
    name: str


@dataclass
class Scene:
    """A ModelBuilder plus the names tasks need (bodies, joints, shapes). ``finalize()`` gives a :class:`Sim`."""

    builder: Any = None  # newton.ModelBuilder
    bodies: dict = field(default_factory=dict)
    joints: dict = field(default_factory=dict)
    boxes: list = field(default_factory=list)

    def __post_init__(self):
        import newton
        from newton.solvers import SolverMuJoCo

        if self.builder is None:
            self.builder = newton.ModelBuilder()
            SolverMuJoCo.register_custom_attributes(self.builder)
        # The table: top face at TABLE_TOP, covering the workspace bounds with a margin.
        self.add_static_box("table", (0.2, 0.0, TABLE_TOP - 0.025), None, (0.6, 0.65, 0.025), palette.TABLE, mu=0.6)

    # ----------------------------------------------------------------------------------------------- shapes
    def _cfg(self, density: float = 500.0, mu: float = 0.8, collides: bool = True):
        import newton

        return newton.ModelBuilder.ShapeConfig(
            density=density,
            mu=mu,
            mu_torsional=0.01,
            mu_rolling=0.0001,
            has_shape_collision=collides,
            has_particle_collision=False,
        )

    def add_box(self, body: int, name: str, pos, quat, half, color, density=500.0, mu=0.8, collides=True, stiff=True) -> int:
        pos = np.asarray(pos, np.float64)
        quat = np.array([0, 0, 0, 1.0]) if quat is None else np.asarray(quat, np.float64)
        half = np.asarray(half, np.float64)
        if np.any(half <= 0):
            raise ValueError(f"add_box {name}: expected positive half extents, got {half.tolist()}")
        sid = self.builder.add_shape_box(
            body,
            xform=wp.transform(wp.vec3(*pos), wp.quat(*quat)),
            hx=float(half[0]),
            hy=float(half[1]),
            hz=float(half[2]),
            cfg=self._cfg(density, mu, collides),
            color=tuple(float(c) for c in color),
            label=name,
            custom_attributes=_STIFF if stiff else None,
        )
        self.boxes.append(BoxShape(body, pos, quat, half, collides, name))
        return sid

    def add_static_box(self, name, pos, quat, half, color, mu=0.8, collides=True) -> int:
        return self.add_box(_STATIC, name, pos, quat, half, color, mu=mu, collides=collides)

    def add_free_box(self, name: str, pos, quat, half, color, mass: float, mu: float = 0.8) -> int:
        """A free rigid box (a block); its density is set from ``mass``."""
        half = np.asarray(half, np.float64)
        quat = np.array([0, 0, 0, 1.0]) if quat is None else np.asarray(quat, np.float64)
        body = self.builder.add_body(xform=wp.transform(wp.vec3(*pos), wp.quat(*quat)), label=name)
        density = mass / float(np.prod(2 * half))
        self.add_box(body, name, (0, 0, 0), None, half, color, density=density, mu=mu)
        self.bodies[name] = body
        return body

    def add_link(self, name: str, pos, quat=None, gravcomp: bool = False) -> int:
        quat = np.array([0, 0, 0, 1.0]) if quat is None else np.asarray(quat, np.float64)
        attrs = {"mujoco:gravcomp": 1.0} if gravcomp else None
        body = self.builder.add_link(xform=wp.transform(wp.vec3(*pos), wp.quat(*quat)), label=name, custom_attributes=attrs)
        self.bodies[name] = body
        return body

    def finalize(self, robot) -> Sim:
        return Sim(self, robot)


def ramp_target(prev: np.ndarray, target: np.ndarray, substep: int) -> np.ndarray:
    """The joint targets of substep ``substep`` (0-based) of a frame: linear from the last frame's targets to this one's.

    Given the whole frame's step at its first substep, the PD mount lurched: at a 0.3 m/s cruise its speed went from
    0.58 m/s at the start of every frame to 0.05 at its end, so a push kicked the block ahead of the fingers (flat blocks
    ran 8-18 cm past the target) and lifts and drags shook a held steak or a dragged cube loose. Ramped, the mount moves
    at the path's speed (0.30 m/s throughout; issue #15, docs/tasks.md).
    """
    return prev + (substep + 1) / SUBSTEPS * (target - prev)


class Sim:
    """A finalized scene: Newton model, MuJoCo solver, double-buffered state, frame stepping."""

    def __init__(self, scene: Scene, robot):
        import newton
        from newton.solvers import SolverMuJoCo

        self.scene = scene
        self.robot = robot
        # One world runs faster on CPU MuJoCo than on a GPU (0.27 s against ~5 s wall per simulated second measured);
        # the GPU pays off only with many batched worlds, which these single-episode tasks do not use.
        self.model = scene.builder.finalize(device="cpu")
        self.state = self.model.state()
        self._next = self.model.state()
        self.control = self.model.control()
        newton.eval_fk(self.model, self.model.joint_q, self.model.joint_qd, self.state)
        self.solver = SolverMuJoCo(
            self.model, use_mujoco_cpu=True, cone="elliptic", impratio=10.0, iterations=50, ls_iterations=20
        )
        self._q_start = self.model.joint_q_start.numpy()
        self._qd_start = self.model.joint_qd_start.numpy()
        self.target = self.control.joint_target_q.numpy().copy()
        self.time = 0.0
        robot.bind(self)
        self._prev_target = self.target.copy()  # the home pose, as bound

    # joint coordinate / dof index of joint j's first axis
    def q_index(self, joint: int) -> int:
        return int(self._q_start[joint])

    def qd_index(self, joint: int) -> int:
        return int(self._qd_start[joint])

    def joint_q(self) -> np.ndarray:
        return self.state.joint_q.numpy()

    def joint_qd(self) -> np.ndarray:
        return self.state.joint_qd.numpy()

    def body_q(self) -> np.ndarray:
        return self.state.body_q.numpy()

    def body_qd(self) -> np.ndarray:
        return self.state.body_qd.numpy()

    def step_frame(self) -> None:
        """Advance one recorded frame (FRAME_DT), the joint targets ramped from the last frame's to the current ones."""
        h = FRAME_DT / SUBSTEPS
        for i in range(SUBSTEPS):
            self.control.joint_target_q.assign(ramp_target(self._prev_target, self.target, i).astype(np.float32))
            self.state.clear_forces()
            self.solver.step(self.state, self._next, self.control, None, h)
            self.state, self._next = self._next, self.state
        self._prev_target = self.target.copy()
        self.time += FRAME_DT

    def world_boxes(self, include_robot: bool = False, bq: np.ndarray | None = None):
        """World-space oriented boxes (centre, R, half, body, name) of every colliding shape."""
        bq = self.body_q() if bq is None else bq
        robot_bodies = set(self.robot.body_ids)
        out = []
        for b in self.scene.boxes:
            if not b.collides or (not include_robot and b.body in robot_bodies):
                continue
            if b.body < 0:
                c, q = b.pos, b.quat
            else:
                p: np.ndarray = bq[b.body, :3].astype(np.float64)
                r: np.ndarray = bq[b.body, 3:].astype(np.float64)
                c = p + quat_to_matrix(r) @ b.pos
                q = quat_mul(r, b.quat)
            out.append((c, quat_to_matrix(q), b.half, b.body, b.name))
        return out
