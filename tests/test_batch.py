"""Batched worlds (tasks.batch): episodes as worlds of one mujoco_warp model, here on Warp's CPU device.

The CPU tests replay each frame as a recorded graph (BatchSim's default; one test checks it against plain launches) and
use short slide_block episodes; the CUDA test runs a mixed batch through generate().
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from mgwarp.tasks import TaskEnv, get_task
from mgwarp.tasks.sim.base import HOME_POSE, episode_rng
from mgwarp.tasks.sim.batch import BatchSim, structure_signature
from mgwarp.tasks.demos.record import derive_seed, generate, plan_episode, run_expert_episode
from mgwarp.tasks.sim.scene import Scene

TASK = "slide_block"
# Episode indices (base seed 0) of three short experts: in [A, B] B ends first, in [C, A] A ends first.
A, B, C = 0, 9, 4


def _episode(index):
    v, s = plan_episode(TASK, 0, index, 0)
    return lambda make_sim: run_expert_episode(TASK, v, s, make_sim)


def _trace(env):
    return (
        np.stack([f.body_q for f in env.frames]),
        np.stack([f.joint_positions for f in env.frames]),
        np.array([f.gripper_open for f in env.frames]),
    )


@pytest.fixture(scope="module")
def runs():
    batch = BatchSim("cpu")
    first = batch.run([_episode(A), _episode(B)])
    second = batch.run([_episode(C), _episode(A)])
    return first, second, batch


def test_batched_experts_succeed(runs):
    first, second, batch = runs
    for env, why in first + second:
        assert env is not None, why
        assert env.success()
        assert env.sim.model.device.is_cpu and env.sim.time == pytest.approx(env.sim.frames_stepped * 0.05)
    assert len(batch.groups) == 1 and batch.groups[0].model.world_count == 2


def test_world_independent_of_partner_index_and_early_finish(runs):
    (a1, _), (b, _) = runs[0]
    (c, _), (a2, _) = runs[1]
    # The barrier ran on after one episode ended, in both directions.
    assert len(b.frames) < len(a1.frames) < len(c.frames)
    for x, y in zip(_trace(a1), _trace(a2)):
        assert x.shape == y.shape and np.array_equal(x, y)


def test_structure_signature_groups_scenes():
    def sig(task, index):
        v, s = plan_episode(task, 0, index, 0)
        env = TaskEnv(get_task(task))
        env.variation, env.seed, env.rng, env.handles = v, s, episode_rng(task, s), {}
        scene = Scene()
        robot = env.robot_factory()
        robot.build(scene, HOME_POSE)
        env.task.build(env, scene, v, env.rng)
        return structure_signature(scene.builder)

    assert len({sig(TASK, k) for k in range(6)}) == 1  # variations differ in poses and colours only
    assert sig(TASK, 0) != sig("open_drawer", 0)


def test_mixed_tasks_in_one_batch():
    """Scenes of different structure (other tasks; meat_off_grill's two item orders) run as separate models, stepped together."""
    eps = [("open_drawer", 0), ("turn_tap", 0), ("meat_off_grill", 0), ("meat_off_grill", 2), ("meat_off_grill", 4)]

    def fn(task, index):
        v, s = plan_episode(task, 0, index, 0)
        return lambda make_sim: run_expert_episode(task, v, s, make_sim)

    batch = BatchSim("cpu")
    results = batch.run([fn(t, k) for t, k in eps])
    for (t, k), (env, why) in zip(eps, results):
        assert env is not None, f"{t} {k}: {why}"
    assert sorted(g.model.world_count for g in batch.groups) == [1, 1, 1, 2]


def test_graph_replay_matches_plain_launches():
    """A frame replayed from the captured graph is bit for bit the frame launched kernel by kernel."""

    def nudge(make_sim):
        env = TaskEnv(get_task(TASK), sim_factory=make_sim)
        env.reset(1, 9)
        pose = env.tip_pose()
        for k in range(6):  # move down and sideways, so contacts and the solver are exercised beyond the settle frames
            env.robot.set_pose_target(env.sim, pose + np.array([0.004 * k, 0.002 * k, -0.01 * k, 0, 0, 0, 0]))
            env._frame()
        return _trace(env)

    plain = BatchSim("cpu", graph=False).run([nudge])[0]
    replay = BatchSim("cpu", graph=True).run([nudge])[0]
    for x, y in zip(plain, replay):
        assert np.array_equal(x, y)


def test_mixed_structures_and_a_failing_episode():
    """Two structures step as two models; an episode raising mid-run leaves the barrier and run() re-raises it."""

    def drawer(make_sim):
        env = TaskEnv(get_task("open_drawer"), sim_factory=make_sim)
        env.reset(0, 3)
        for _ in range(3):
            env.sim.step_frame()
        return env

    def failing(make_sim):
        env = TaskEnv(get_task(TASK), sim_factory=make_sim)
        env.reset(0, 5)
        raise RuntimeError("expert broke")

    batch = BatchSim("cpu")
    with pytest.raises(RuntimeError, match="expert broke"):
        batch.run([drawer, failing])
    assert len(batch.groups) == 2
    assert batch.timing["frames"] == 5 + 3  # the settle frames, then the drawer alone


def test_generate_batched_retries_and_resumes(tmp_path, monkeypatch):
    import mgwarp.tasks.demos.record as demos

    real = demos.run_expert_episode
    first_seed = derive_seed(0, TASK, 0, 0)

    def flaky(task, variation, seed, sim_factory=None, bounds=None):
        if seed == first_seed:  # attempt 0 fails without touching the batch; the retry runs in the next wave
            return None, "forced failure"
        return real(task, variation, seed, sim_factory, bounds)

    monkeypatch.setattr(demos, "run_expert_episode", flaky)
    reports = generate([TASK], 1, "train", tmp_path, 0, 1, 16, 0, ["front"], 10, batch_worlds=2, batch_device="cpu")
    assert len(reports) == 1 and reports[0]["ok"], reports
    assert reports[0]["seed"] == derive_seed(0, TASK, 0, 1) and "forced failure" in reports[0]["failures"][0]
    index = json.loads((tmp_path / "train" / "index.json").read_text())
    assert [e["seed"] for e in index["episodes"]] == [reports[0]["seed"]]
    assert generate([TASK], 1, "train", tmp_path, 0, 1, 16, 0, ["front"], 10, batch_worlds=2, batch_device="cpu") == []


def test_bad_arguments():
    with pytest.raises(ValueError, match="device"):
        BatchSim("tpu")
    with pytest.raises(ValueError, match="--batch-worlds"):
        generate([TASK], 1, "train", "/nonexistent", 0, 1, 16, 0, ["front"], 10, batch_worlds=-1)
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA device"):
            BatchSim("cuda")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA test: batched worlds on the GPU")
def test_cuda_mixed_batch_generates(tmp_path):
    tasks = ["open_drawer", "slide_block", "push_buttons", "meat_off_grill"]
    reports = generate(tasks, 4, "train", tmp_path, 0, 1, 32, 2, ["front"], 10, batch_worlds=16, batch_device="cuda")
    assert len(reports) == 16 and all(r["ok"] for r in reports), [r["failures"] for r in reports]
