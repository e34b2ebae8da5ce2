"""Issue #5 tasks (close_jar, ...): registry, variations and instructions, expert success over seeds covering distinct
variations, success false at reset and before the expert's end, strictness of the success checks, determinism."""

import math

import numpy as np
import pytest

from mgwarp.tasks import TaskEnv, get_task, list_tasks

TASKS = {"close_jar": 20, "turn_tap": 2, "meat_off_grill": 2, "put_in_drawer": 3, "sweep_to_dustpan": 2, "drag_stick": 20}
INSTRUCTIONS = {
    "close_jar": (0, "close the red jar"),
    "turn_tap": (1, "turn right tap"),
    "meat_off_grill": (0, "take the chicken off the grill"),
    "put_in_drawer": (2, "put the item in the top drawer"),
    "sweep_to_dustpan": (0, "sweep dirt to the short dustpan"),
    "drag_stick": (15, "use the stick to drag the cube onto the azure target"),
}

CASES = [
    ("close_jar", 0, 1),
    ("close_jar", 7, 3),
    ("close_jar", 19, 4),
    ("turn_tap", 0, 1),
    ("turn_tap", 1, 2),
    ("meat_off_grill", 0, 1),
    ("meat_off_grill", 1, 2),
    ("put_in_drawer", 0, 1),
    ("put_in_drawer", 1, 2),
    ("put_in_drawer", 2, 3),
    ("sweep_to_dustpan", 0, 2),
    ("sweep_to_dustpan", 1, 5),
    ("drag_stick", 0, 220),
    ("drag_stick", 9, 229),
    ("drag_stick", 19, 239),
]


def test_registry_and_variation_counts():
    assert set(list_tasks()) >= set(TASKS)
    assert {n: get_task(n).variation_count for n in TASKS} == TASKS
    assert sum(get_task(n).variation_count for n in list_tasks()) == 166  # the paper's suite


@pytest.mark.parametrize("name", sorted(TASKS))
def test_instructions_and_sampler(name):
    t = get_task(name)
    texts = [t.instruction(v) for v in range(t.variation_count)]
    assert len(set(texts)) == t.variation_count
    v, text = INSTRUCTIONS[name]
    assert t.instruction(v) == text
    rng = np.random.default_rng(0)
    assert {t.sample_variation(rng) for _ in range(400)} == set(range(t.variation_count))
    with pytest.raises(ValueError, match="variation"):
        t.instruction(t.variation_count)


def _run(name, variation, seed):
    """Run the expert as mg generate-demos does (recording: the motion layer's settle waits read the recorded frames);
    returns (env, success after each action)."""
    env = TaskEnv(get_task(name), record=True)
    env.reset(variation, seed)
    assert not env.success(), f"{name} variation {variation} seed {seed}: success must be false at reset"
    trace = []
    for action in env.task.expert(env):
        r = env.step(action)
        assert r.ok, r.reason
        trace.append(env.success())
    return env, trace


@pytest.mark.parametrize("name,variation,seed", CASES)
def test_expert_solves(name, variation, seed):
    env, trace = _run(name, variation, seed)
    assert trace[-1], f"{name} variation {variation} seed {seed}: expert finished but success is false"
    # Success comes only with the last actions (the final push / the release and retreat), never along the way.
    last = 1 if name == "drag_stick" else 2  # the drag; the release and lift (close_jar: the turn and release)
    assert not any(trace[: len(trace) - last]), trace


def test_close_jar_is_strict():
    """A lid seated and screwed on the other jar is a failure (a seated lid not yet turned, or still held, fails in
    test_expert_solves: success is false until the expert's last actions)."""
    env = TaskEnv(get_task("close_jar"), record=True)
    env.reset(3, 8)
    h = env.handles
    h["target"], h["distractor"] = h["distractor"], h["target"]  # the expert now closes the wrong jar
    actions = env.task.expert(env)
    states = []
    for a in actions:
        assert env.step(a).ok
        states.append((env.task._seated(env, h["target"]), env.task._engaged(env, h["target"]), h["turn"]))
    assert states[-1][0] and states[-1][2] < -math.radians(60)  # it did seat and screw the lid on that jar
    engaged_before_turn = [s for s in states if s[1]][0]  # the plug went into the mouth before the lid turned
    assert not engaged_before_turn[0] or engaged_before_turn == states[-1]
    assert abs(engaged_before_turn[2]) < math.radians(5)
    h["target"], h["distractor"] = h["distractor"], h["target"]
    h["turn"] = -math.pi  # even with a (fake) full turn recorded, the named jar has no lid on it
    assert not env.success()


def test_turn_tap_wrong_handle_fails():
    env = TaskEnv(get_task("turn_tap"), record=True)
    env.reset(0, 5)
    env.handles["side"] = "right"  # the expert turns the right tap instead of the named left one
    for a in env.task.expert(env):
        assert env.step(a).ok
    assert env.success()  # ... which is success for "turn right tap"
    env.handles["side"] = "left"
    assert not env.success()
    assert env.joint_position("tap_left") < math.radians(5)


def test_meat_off_grill_wrong_item_fails():
    env = TaskEnv(get_task("meat_off_grill"), record=True)
    env.reset(1, 6)
    env.handles["item"] = "chicken"  # the expert takes the chicken although the steak is named
    for a in env.task.expert(env):
        assert env.step(a).ok
    assert env.success()
    env.handles["item"] = "steak"
    assert not env.success()


def test_put_in_drawer_wrong_drawer_fails():
    env = TaskEnv(get_task("put_in_drawer"), record=True)
    env.reset(0, 4)
    env.handles["drawer"] = 2  # the expert fills the top drawer although the bottom one is named
    for a in env.task.expert(env):
        assert env.step(a).ok
    assert env.success()
    env.handles["drawer"] = 0
    assert not env.success()


def test_sweep_into_the_other_dustpan_fails():
    env = TaskEnv(get_task("sweep_to_dustpan"), record=True)
    env.reset(0, 10)
    env.handles["size"] = "tall"  # the expert sweeps into the tall dustpan although the short one is named
    for a in env.task.expert(env):
        assert env.step(a).ok
    assert env.success()
    env.handles["size"] = "short"
    assert not env.success()


@pytest.mark.parametrize("name", sorted(TASKS))
def test_determinism(name):
    """Two resets with one seed give the same scene and the same first expert actions' trajectory, bit for bit."""
    runs = []
    for _ in range(2):
        env = TaskEnv(get_task(name))
        env.reset(1, 77)
        q0 = env.sim.body_q().copy()
        for k, action in enumerate(env.task.expert(env)):
            assert env.step(action).ok
            if k == 2:
                break
        runs.append((q0, np.stack([f.body_q for f in env.frames])))
    (a0, at), (b0, bt) = runs
    assert np.array_equal(a0, b0)
    assert at.shape == bt.shape and np.array_equal(at, bt)
    other = TaskEnv(get_task(name))
    other.reset(1, 78)
    assert not np.allclose(other.sim.body_q(), a0)
