"""Tasks: registry, variations, instructions, expert success over seeds and distinct variations, success false at reset,
and the motion layer's planning failures and lift-over paths."""

import numpy as np
import pytest

from mgwarp.tasks import PlanningError, TaskEnv, get_task, list_tasks
from mgwarp.geometry import down_quat
from mgwarp.tasks.sim.motion import Action, plan

CASES = [
    ("open_drawer", 0, 11),
    ("open_drawer", 1, 12),
    ("open_drawer", 2, 13),
    ("slide_block", 0, 21),
    ("slide_block", 1, 22),
    ("slide_block", 2, 23),
    ("slide_block", 3, 24),
    ("push_buttons", 0, 31),
    ("push_buttons", 4, 32),
    ("push_buttons", 8, 33),
    ("stack_blocks", 3, 41),
    ("stack_blocks", 37, 42),
]


def test_registry_and_variation_counts():
    assert set(list_tasks()) >= {"open_drawer", "slide_block", "push_buttons", "stack_blocks"}
    counts = {n: get_task(n).variation_count for n in ["open_drawer", "slide_block", "push_buttons", "stack_blocks"]}
    assert counts == {"open_drawer": 3, "slide_block": 4, "push_buttons": 50, "stack_blocks": 60}
    with pytest.raises(ValueError, match="task"):
        get_task("close_jarr")


def test_instructions_cover_every_variation():
    t = get_task("push_buttons")
    texts = {t.instruction(v) for v in range(t.variation_count)}
    assert len(texts) == 50
    assert {s.count("then") for s in texts} == {0, 1, 2}
    assert get_task("open_drawer").instruction(2) == "open the top drawer"
    assert get_task("stack_blocks").instruction(0) == "stack two red blocks"
    assert get_task("stack_blocks").instruction(59) == "stack four white blocks"
    assert get_task("slide_block").instruction(1) == "slide the block to blue target"
    with pytest.raises(ValueError, match="variation"):
        get_task("open_drawer").instruction(3)


def test_sampler_reaches_every_variation():
    for name in ["open_drawer", "slide_block"]:
        t = get_task(name)
        rng = np.random.default_rng(0)
        assert {t.sample_variation(rng) for _ in range(200)} == set(range(t.variation_count))


@pytest.mark.parametrize("name,variation,seed", CASES)
def test_expert_solves(name, variation, seed):
    env = TaskEnv(get_task(name), record=False)
    env.reset(variation, seed)
    assert not env.success(), "success must be false at reset"
    r = env.run_expert()
    assert r.ok, r.reason
    assert env.success(), f"{name} variation {variation} seed {seed}: expert finished but success is false"


@pytest.fixture(scope="module")
def drawer_env():
    env = TaskEnv(get_task("open_drawer"))
    env.reset(0, 5)
    return env


def test_out_of_bounds_and_unreachable_are_planning_failures(drawer_env):
    env = drawer_env
    before = env.tip_pose().copy()
    n = len(env.frames)
    r = env.step(np.concatenate([[0.2, 0.0, 2.0], down_quat(0.0), [1, 0]]))
    assert not r.ok and "outside the scene bounds" in r.reason and len(env.frames) == n
    sideways = np.array([0.7071068, 0.0, 0.0, 0.7071068])  # approach axis along world y: the mount's singular pose
    r = env.step(np.concatenate([[0.2, 0.0, 1.0], sideways, [1, 0]]))
    assert not r.ok and "unreachable" in r.reason
    assert np.allclose(env.tip_pose(), before, atol=1e-4)
    with pytest.raises(ValueError, match="action"):
        env.step(np.zeros(8))


def test_lift_over_when_the_straight_path_collides(drawer_env):
    env = drawer_env
    cab = env.handles["cabinet"]
    R, o = cab["R"], cab["origin"]
    q = down_quat(0.0)
    # From in front of the cabinet, low, to behind it at the same height: straight through the carcass.
    a = o + R @ np.array([0.30, 0.0, 0.12])
    b = o + R @ np.array([-0.28, 0.0, 0.12])
    r = env.step(Action(a, q, True, True))
    assert r.ok
    path = plan(env.sim, env.robot, Action(b, q, True, False))
    assert len(path) == 4 and path[1][2] > 0.752 + 0.37  # up over the cabinet top, across, down
    assert len(plan(env.sim, env.robot, Action(b, q, True, True))) == 2  # ignoring collisions: straight
    inside = o + R @ np.array([0.0, 0.0, 0.2])
    with pytest.raises(PlanningError, match="collides"):
        plan(env.sim, env.robot, Action(inside, q, True, False))


def test_a_grasp_is_one_keyframe_and_recording_does_not_change_the_physics():
    """The fingers' frames are stepped, not recorded (RLBench's record_gripper_closing=False): a move that closes the
    gripper on arrival is one keyframe, the recorded frame after the change has the fingers still on the block, and the
    move after it starts without a stop. Recording or not follows the same physics."""
    from mgwarp.tasks.demos.keyframes import discover_keyframes
    from mgwarp.tasks.library.stack_blocks import _grasp_yaw

    ends = []
    for record in (True, False):
        env = TaskEnv(get_task("stack_blocks"), record=record)
        env.reset(3, 41)
        p = env.body_pose(env.handles["targets"][0])
        q = down_quat(_grasp_yaw(p[3:]))
        steps = [
            Action(p[:3] + (0, 0, 0.1), q, True, False),
            Action(p[:3] + (0, 0, 0.004), q, False, True),
            Action(p[:3] + (0, 0, 0.1), q, False, True),
        ]
        n = []
        for a in steps:
            assert env.step(a).ok
            n.append(len(env.frames))
        ends.append((env.sim.body_q().copy(), env.frame_count))
        if record:
            fr = env.frames
            change = n[1] - 1  # the close's only recorded frame is the last of its move
            assert fr[change].gripper_open == 0 and fr[change - 1].gripper_open == 1
            assert env.frame_count > len(fr) - 1  # frames were stepped without being recorded
            assert np.all(np.abs(fr[change].joint_velocities) < 0.1)  # arm and fingers still: the fingers have closed
            kf = discover_keyframes([f.gripper_open for f in fr], np.stack([f.joint_velocities for f in fr]))
            # above the block, the close, then only where the lift stops (its arrival and settle frames are its last)
            assert kf[0] < n[0] and kf[1] == change and n[2] - 6 <= kf[2] and len(kf) <= 4, (kf, n)
            assert env.body_pose(env.handles["targets"][0])[2] > p[2] + 0.08  # the grasp held: the block came up
    assert np.array_equal(ends[0][0], ends[1][0]) and ends[0][1] == ends[1][1]


def test_a_release_opens_the_fingers_at_their_speed():
    """A release ramps the finger targets at FINGER_OPEN_SPEED from where the fingers are (a held, turned jar lid let go
    in one frame sprang back on sub-mm differences), and the motion layer waits for the opening to finish; a grasp still
    closes in the fast stroke."""
    from mgwarp.tasks.sim.robot import FINGER_OPEN_SPEED, FINGER_TRAVEL
    from mgwarp.tasks.sim.scene import FRAME_DT

    env = TaskEnv(get_task("slide_block"), record=False)
    env.reset(0, 7000)
    tip = env.tip_pose()
    n0 = env.frame_count
    assert env.step(np.concatenate([tip, [0, 0]])).ok  # close on the spot: nothing between the fingers
    closing = env.frame_count - n0
    assert np.all(env.robot.finger_positions(env.sim) < 1e-3)
    ramp = env.robot.release_ramp(env.sim)
    steps = np.diff(np.stack([env.robot.finger_positions(env.sim)] + ramp), axis=0)
    assert np.all(steps > 0) and np.all(steps <= FINGER_OPEN_SPEED * FRAME_DT + 1e-12)
    assert np.allclose(ramp[-1], FINGER_TRAVEL) and len(ramp) >= 7
    targets = []
    set_targets = env.robot.set_finger_targets
    env.robot.set_finger_targets = lambda sim, t: (targets.append(np.array(t, float)), set_targets(sim, t))
    n0 = env.frame_count
    assert env.step(np.concatenate([tip, [1, 0]])).ok
    assert len(targets) == len(ramp) and np.allclose(targets, ramp)
    assert env.frame_count - n0 > len(ramp) > closing
    assert np.all(np.abs(env.robot.finger_positions(env.sim) - FINGER_TRAVEL) < 1e-3)


def test_joint_targets_ramp_across_a_frames_substeps():
    """Each substep's joint targets lie on the line from the last frame's targets to this frame's (the batch kernel and
    the CPU Sim alike), so the mount moves at the path's speed: given the whole step at the first substep it lurched
    (0.05-0.58 m/s within every frame of a 0.3 m/s cruise) and kicked pushed blocks ahead of the fingers."""
    import warp as wp

    from mgwarp.tasks.sim.batch import _ramp
    from mgwarp.tasks.sim.motion import LINEAR_SPEED
    from mgwarp.tasks.sim.scene import SUBSTEPS, ramp_target

    rng = np.random.default_rng(0)
    prev, target = rng.normal(size=13), rng.normal(size=13)
    steps = np.stack([ramp_target(prev, target, i) for i in range(SUBSTEPS)])
    assert np.allclose(steps[-1], target) and np.allclose(np.diff(steps, axis=0), (target - prev) / SUBSTEPS)
    out = wp.zeros(13, dtype=wp.float32, device="cpu")
    p32, t32 = (wp.array(x.astype(np.float32), dtype=wp.float32, device="cpu") for x in (prev, target))
    for i in range(SUBSTEPS):
        wp.launch(_ramp, dim=13, inputs=[p32, t32, (i + 1) / SUBSTEPS], outputs=[out], device="cpu")
        assert np.allclose(out.numpy(), steps[i], atol=1e-6)

    env = TaskEnv(get_task("slide_block"), record=False)
    env.reset(0, 7000)
    speeds, step = [], env.sim.solver.step

    def traced(*a, **k):
        step(*a, **k)
        speeds.append(float(np.linalg.norm(a[1].body_qd.numpy()[env.robot.palm][:3])))

    env.sim.solver.step = traced
    tip = env.tip_pose()
    assert env.step(np.concatenate([tip[:3] + (0.0, 0.2, 0.0), tip[3:], [1, 1]])).ok
    cruise = np.array(speeds[4 * SUBSTEPS : -6 * SUBSTEPS])  # past the acceleration, before the end of the path
    assert len(cruise) >= 5 * SUBSTEPS and np.all(np.abs(cruise - LINEAR_SPEED) < 0.1 * LINEAR_SPEED), cruise.round(3)
