"""Tasks and the environment that runs them.

A :class:`Task` is stateless configuration: variation count, instruction, how to build the scene for (variation, rng),
a scripted expert (a generator of actions that may look at the live scene), and a physical success check. Everything an
episode owns lives in :class:`TaskEnv`: the Newton scene, the robot, per-episode handles (``env.handles``) and the
recorded frames. ``TaskEnv.reset(variation, seed)`` is deterministic: the same task, variation and seed give the same
scene and, on CPU, the same trajectory bit for bit.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from typing import Any
from collections.abc import Iterator

import numpy as np

from mgwarp.geometry import down_quat
from .motion import Action, PlanningError, plan, trajectory
from .motion import GRIPPER_FRAMES, SETTLE_FRAMES
from .robot import FloatingGripper
from .scene import FRAME_DT, SCENE_BOUNDS, Scene

HOME_POSE = np.concatenate([[0.25, 0.0, 1.2], down_quat(0.0)])
SETTLE_START_FRAMES = 5
MAX_FRAMES = 1500


class Task:
    """Subclasses set ``name``, ``variation_count`` and implement the four hooks below."""

    name: str = ""
    variation_count: int = 1

    def check_variation(self, variation: int) -> int:
        if not isinstance(variation, (int, np.integer)) or not 0 <= int(variation) < self.variation_count:
            raise ValueError(f"variation: expected an integer in [0, {self.variation_count}) for {self.name}, got {variation!r}")
        return int(variation)

    def sample_variation(self, rng: np.random.Generator) -> int:
        return int(rng.integers(self.variation_count))

    def instruction(self, variation: int) -> str:
        raise NotImplementedError

    def build(self, env: TaskEnv, scene: Scene, variation: int, rng: np.random.Generator) -> None:
        """Add the task's objects to ``scene``; keep what later hooks need in ``env.handles``."""
        raise NotImplementedError

    def expert(self, env: TaskEnv) -> Iterator[Action]:
        """Yield the demonstration's actions; it may read the live scene between actions."""
        raise NotImplementedError

    def success(self, env: TaskEnv) -> bool:
        raise NotImplementedError

    def on_frame(self, env: TaskEnv) -> None:
        """Called after every physics frame (tasks that track events, e.g. button presses, override it)."""


@dataclass
class Frame:
    """What is recorded after each physics frame (images are rendered later from ``body_q``)."""

    body_q: np.ndarray
    tip_pose: np.ndarray
    gripper_open: float
    finger_positions: np.ndarray
    joint_positions: np.ndarray
    joint_velocities: np.ndarray
    ignore_collisions: float


@dataclass
class StepResult:
    ok: bool
    reason: str = ""
    frames: int = 0


# Version of episode_rng's draws, recorded in a demo split's index.json: stored demos rebuild their scenes from (variation,
# seed) only under the draw they were made with (1: the variation entered the draw, demos made before 2026-12-15).
SCENE_DRAW = 2


def episode_rng(task_name: str, seed: int) -> np.random.Generator:
    """The scene's random draws: the seed decides the scene, the variation only what the task makes of it (the target,
    a colour), so episodes of one seed under several variations share their layout (``data.instructions_per_scene``)."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, zlib.crc32(task_name.encode())])


@dataclass
class TaskEnv:
    task: Task
    robot_factory: type = FloatingGripper
    record: bool = True
    bounds: tuple = SCENE_BOUNDS
    handles: dict = field(default_factory=dict)
    frames: list = field(default_factory=list)
    sim_factory: Any = None  # (scene, robot) -> Sim-like; None: the scene's own CPU Sim (tasks.batch gives batched worlds)

    def reset(self, variation: int, seed: int) -> None:
        variation = self.task.check_variation(variation)
        if not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed: expected a non-negative integer, got {seed!r}")
        self.variation, self.seed = variation, int(seed)
        self.rng = episode_rng(self.task.name, seed)
        self.handles = {}
        self.frames = []
        self.last: Frame | None = None  # the latest physics frame, recorded or not
        self.frame_count = 0  # physics frames since reset (the settle frames excluded), with or without recording
        self.scene = Scene()
        self.robot = self.robot_factory()
        self.robot.build(self.scene, HOME_POSE)
        self.task.build(self, self.scene, variation, self.rng)
        self.sim = self.scene.finalize(self.robot) if self.sim_factory is None else self.sim_factory(self.scene, self.robot)
        self.open = True
        self.ignore = False
        self.planning_failure = ""
        for _ in range(SETTLE_START_FRAMES):  # let objects come to rest; not recorded
            self.sim.step_frame()
        self._record()

    @property
    def instruction(self) -> str:
        return self.task.instruction(self.variation)

    # --------------------------------------------------------------------------------------------- stepping
    def _frame(self, keep: bool = True) -> None:
        if self.frame_count >= MAX_FRAMES:
            raise PlanningError(f"episode exceeded {MAX_FRAMES} frames")
        self.frame_count += 1
        self.sim.step_frame()
        self.task.on_frame(self)
        self._record(keep)

    def _record(self, keep: bool = True) -> None:
        # Every physics frame becomes ``self.last`` (the motion layer's settle and gripper waits read its joint velocities,
        # so recording or not, and kept or not, the physics is the same); ``keep`` frames are appended to the recording.
        # Without ``record`` only the latest frame is kept.
        r, s = self.robot, self.sim
        q = r.joint_positions(s)
        # Robot joint velocities as finite differences over one physics frame (what the keyframe heuristic thresholds).
        qd = (q - self.last.joint_positions) / FRAME_DT if self.last is not None else np.zeros_like(q)
        f = Frame(
            body_q=s.body_q().copy(),
            tip_pose=r.tip_pose(s),
            gripper_open=float(self.open),
            finger_positions=r.finger_positions(s),
            joint_positions=q,
            joint_velocities=qd,
            ignore_collisions=float(self.ignore),
        )
        self.last = f
        if not keep:
            return
        if self.record:
            self.frames.append(f)
        else:
            self.frames = [f]

    def step(self, action) -> StepResult:
        """Execute one keyframe action (an :class:`Action` or 9 numbers). A planning failure moves nothing."""
        if not isinstance(action, Action):
            action = Action.from_array(action)
        try:
            waypoints = plan(self.sim, self.robot, action, self.bounds)
        except PlanningError as e:
            self.planning_failure = e.reason
            return StepResult(False, e.reason, 0)
        n0 = self.frame_count
        self.ignore = action.ignore_collisions
        for pose in trajectory(waypoints, FRAME_DT):
            self.robot.set_pose_target(self.sim, pose)
            self._frame()
        self.robot.set_pose_target(self.sim, action.pose)
        if action.open != self.open:
            # As in RLBench, the gripper acts on arrival while the arm settles: the arrival and the gripper change are
            # one keyframe for PerAct's heuristic (settling first, then acting, made it count three). Also as in RLBench
            # (record_gripper_closing=False), the frames while the fingers move are stepped but not recorded, only the
            # one where they have stopped: recorded, the last of them was a stop, a second keyframe for the change.
            # A release opens the fingers over several frames (robot.FINGER_OPEN_SPEED); the wait for them to stop
            # starts when the ramp's last target is set.
            self.open = action.open
            ramp = self.robot.release_ramp(self.sim) if action.open else []
            if not action.open:
                self.robot.set_gripper_target(self.sim, False)
            for k in range(len(ramp) + GRIPPER_FRAMES[1]):
                if k < len(ramp):
                    self.robot.set_finger_targets(self.sim, ramp[k])
                self._frame(keep=False)
                assert self.last is not None  # _frame() just set it
                v = np.abs(self.last.joint_velocities)
                if k + 1 >= len(ramp) + GRIPPER_FRAMES[0] and np.all(v < 0.05):  # fingers closed (within 0.1 mm) or open
                    break
            self._record_last()
        else:
            for k in range(SETTLE_FRAMES[1]):
                self._frame()
                assert self.last is not None  # _frame() just set it
                if k + 1 >= SETTLE_FRAMES[0] and np.all(np.abs(self.last.joint_velocities) < 0.05):
                    break
        return StepResult(True, "", self.frame_count - n0)

    def _record_last(self) -> None:
        if self.record:
            self.frames.append(self.last)
        else:
            self.frames = [self.last]

    def run_expert(self, trim: bool = True) -> StepResult:
        """Run the task's expert to the end; a planning failure stops it.

        With ``trim`` the recording ends at the first frame the robot is at rest after the last motion (so the
        demonstration's last keyframe is where it stopped, not a few idle frames later).
        """
        for action in self.task.expert(self):
            r = self.step(action)
            if not r.ok:
                return r
        if trim and self.record:
            last = len(self.frames) - 1
            k = last
            # Never past a gripper change: its frame is the only one recorded with the new state.
            while (
                k > 1
                and np.all(np.abs(self.frames[k - 1].joint_velocities) < 0.1)
                and self.frames[k - 1].gripper_open == self.frames[k].gripper_open
            ):
                k -= 1
            del self.frames[k + 1 :]
        return StepResult(True, "", len(self.frames))

    def success(self) -> bool:
        return bool(self.task.success(self))

    # --------------------------------------------------------------------------------------------- helpers for tasks
    def body_pose(self, name: str) -> np.ndarray:
        q = self.sim.body_q()[self.scene.bodies[name]].astype(np.float64)
        return q

    def joint_position(self, name: str) -> float:
        return float(self.sim.joint_q()[self.sim.q_index(self.scene.joints[name])])

    def tip_pose(self) -> np.ndarray:
        return self.robot.tip_pose(self.sim)
