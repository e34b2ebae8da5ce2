"""Demo generation: HDF5 round trip, determinism (bit for bit on CPU), resume after an interrupted run, mg inspect."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from mgwarp.cli.app import app
from mgwarp.data.episode import read_episode, write_episode
from mgwarp.tasks.demos.record import plan_episode, record_episode

SIZE, VIEWS = 32, 2


@pytest.fixture(scope="module")
def episode_pair():
    v, s = plan_episode("slide_block", 7, 0, 0)
    a, why = record_episode("slide_block", v, s, "train", image_size=SIZE, views=VIEWS)
    assert a is not None, why
    b, why = record_episode("slide_block", v, s, "train", image_size=SIZE, views=VIEWS)
    assert b is not None, why
    return a, b


def test_episode_contents(episode_pair):
    ep, _ = episode_pair
    T = ep.num_frames
    assert ep.success and ep.instruction.startswith("slide the block to ")
    assert ep.cameras["front"].rgb.shape == (T, SIZE, SIZE, 3) and ep.cameras["front"].rgb.dtype == np.uint8
    d = ep.cameras["front"].depth
    assert d.shape == (T, SIZE, SIZE) and 0.5 < float(np.median(d[d > 0])) < 3.0
    assert ep.keyframes[-1] == T - 1 and len(ep.keyframes) >= 3
    assert set(ep.keyframes.tolist()) <= set(ep.view_frames.tolist())
    assert set(range(0, T, 10)) <= set(ep.view_frames.tolist())
    assert ep.view_rgb.shape == (len(ep.view_frames), VIEWS, SIZE, SIZE, 3)
    # Keyframe actions are the gripper pose at the keyframes.
    assert np.allclose(ep.actions[:, :7], ep.gripper_pose[ep.keyframes])
    assert np.allclose(np.linalg.norm(ep.actions[:, 3:7], axis=1), 1.0, atol=1e-5)


def test_determinism_bit_for_bit(episode_pair):
    a, b = episode_pair
    for name in ["gripper_pose", "joint_positions", "joint_velocities", "keyframes", "actions", "view_rgb", "view_depth"]:
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert np.array_equal(a.cameras["front"].rgb, b.cameras["front"].rgb)
    assert np.array_equal(a.cameras["front"].depth, b.cameras["front"].depth)


def test_hdf5_round_trip(episode_pair, tmp_path):
    ep, _ = episode_pair
    p = write_episode(tmp_path / "e.h5", ep)
    r = read_episode(p)
    assert (r.task, r.variation, r.seed, r.instruction, r.success) == (ep.task, ep.variation, ep.seed, ep.instruction, True)
    assert np.array_equal(r.keyframes, ep.keyframes) and np.array_equal(r.actions, ep.actions)
    assert np.array_equal(r.cameras["front"].rgb, ep.cameras["front"].rgb)
    assert np.allclose(r.cameras["front"].depth, ep.cameras["front"].depth, atol=6e-4)
    assert np.array_equal(r.view_rgb, ep.view_rgb) and np.array_equal(r.view_frames, ep.view_frames)


def _config(tmp_path):
    cfg = tmp_path / "exp.yaml"
    cfg.write_text(f"tasks: [slide_block]\ndata:\n  image_size: {SIZE}\n  supervision_views: {VIEWS}\n")
    return cfg


def test_generate_resume_index_and_inspect(tmp_path):
    runner = CliRunner()
    out = tmp_path / "data"
    cfg = _config(tmp_path)
    args = ["generate-demos", "--config", str(cfg), "--tasks", "slide_block", "--out", str(out), "--seed", "3"]
    r = runner.invoke(app, args + ["--episodes", "1"])
    assert r.exit_code == 0, r.output
    first = out / "train/slide_block/episode_0000.h5"
    mtime = first.stat().st_mtime_ns
    # An interrupted run leaves at most a hidden temporary file: it is not an episode and does not block the rerun.
    (first.parent / ".episode_0001.h5.abc.tmp").write_bytes(b"partial")
    r = runner.invoke(app, args + ["--episodes", "2"])
    assert r.exit_code == 0, r.output
    assert "1 already complete, 1 to build" in r.output
    assert first.stat().st_mtime_ns == mtime
    index = json.loads((out / "train/index.json").read_text())
    files = [e["file"] for e in index["episodes"]]
    assert files == ["slide_block/episode_0000.h5", "slide_block/episode_0001.h5"]
    assert all(len(e["sha256"]) == 64 for e in index["episodes"])
    sheet = tmp_path / "sheet.png"
    r = runner.invoke(app, ["inspect", str(first), "--out", str(sheet)])
    assert r.exit_code == 0, r.output
    assert "keyframes" in r.output and sheet.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_bad_input_exits_2(tmp_path):
    runner = CliRunner()
    r = runner.invoke(app, ["generate-demos", "--tasks", "no_such_task", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "--tasks" in r.stderr
    r = runner.invoke(app, ["generate-demos", "--tasks", "slide_block", "--split", "val", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "--split" in r.stderr
    r = runner.invoke(app, ["inspect", str(tmp_path / "missing.h5")])
    assert r.exit_code == 2 and "not found" in r.stderr


def test_data_bounds_reach_the_expert_planner(tmp_path, monkeypatch):
    """The experiment's data.bounds is the box the expert's planner keeps targets in (demo generation through ensure_demos
    and generate-demos), not only the voxel grid's."""
    import mgwarp.tasks.demos.record as D
    from mgwarp.config import load_experiment

    seen = []

    def no_physics(task, variation, seed, sim_factory=None, bounds=None):
        seen.append(tuple(bounds))
        return None, "stopped before physics"

    monkeypatch.setattr(D, "run_expert_episode", no_physics)
    box = [-0.2, -0.4, 0.7, 0.6, 0.4, 1.5]
    exp = load_experiment(
        "quick",
        [f"data.root={tmp_path}", "tasks=[slide_block]", "data.train_episodes=1", "data.val_episodes=0", f"data.bounds={box}"],
    )
    with pytest.raises(RuntimeError, match="failed after retries"):
        D.ensure_demos(exp, "train", log=lambda *_: None)
    assert seen and set(seen) == {tuple(box)}
    seen.clear()
    cfg = tmp_path / "exp.yaml"
    cfg.write_text(f"tasks: [slide_block]\ndata:\n  bounds: {box}\n")
    r = CliRunner().invoke(app, ["generate-demos", "--config", str(cfg), "--episodes", "1", "--out", str(tmp_path / "cli")])
    assert r.exit_code == 1 and seen and set(seen) == {tuple(box)}, r.output


def test_scene_groups_share_one_scene_under_distinct_instructions(tmp_path):
    from mgwarp.data.store import write_index, episode_path
    from mgwarp.tasks import get_task
    from mgwarp.tasks.sim.base import SCENE_DRAW, TaskEnv
    from mgwarp.tasks.demos.record import check_scene_draw, generate

    # Without groups every episode has its own seed; with groups of 3 consecutive episodes share one seed under the
    # three variations, and the next group draws another.
    plain = [plan_episode("open_drawer", 5, k, 0) for k in range(6)]
    assert len({s for _, s in plain}) == 6 and plain == [plan_episode("open_drawer", 5, k, 0, "train", 1) for k in range(6)]
    grouped = [plan_episode("open_drawer", 5, k, 0, "train", 3) for k in range(6)]
    for g in (grouped[:3], grouped[3:]):
        assert len({s for _, s in g}) == 1 and sorted(v for v, _ in g) == [0, 1, 2]
    assert grouped[0][1] != grouped[3][1]
    # A retry leaves the group's scene; its variation stays.
    v1, s1 = plan_episode("open_drawer", 5, 1, 1, "train", 3)
    assert v1 == grouped[1][0] and s1 != grouped[1][1]
    # One scene: the seed draws the layout, the variation only the target (so eval and replay rebuild it from the
    # episode's own (variation, seed)).
    s = grouped[0][1]
    poses = []
    for v, _ in grouped[:3]:
        env = TaskEnv(get_task("open_drawer"), record=False)
        env.reset(v, s)
        poses.append(env.sim.body_q().copy())
    assert all(np.array_equal(p, poses[0]) for p in poses[1:])
    assert len({get_task("open_drawer").instruction(v) for v, _ in grouped[:3]}) == 3
    with pytest.raises(ValueError, match="turn_tap's 2 variation"):
        plan_episode("turn_tap", 5, 0, 0, "train", 3)
    # A split built with one grouping is not extended with another (before any work).
    p = episode_path(tmp_path, "train", "open_drawer", 0)
    p.parent.mkdir(parents=True)
    p.write_bytes(b"not an episode")
    write_index(tmp_path, "train", 0, log=lambda m: None, scene_draw=SCENE_DRAW)
    with pytest.raises(ValueError, match="instructions_per_scene.*built with 1, got 3"):
        generate(["open_drawer"], 3, "train", tmp_path, 0, 1, SIZE, VIEWS, ["front"], 10, log=lambda m: None, scene_group=3)
    # Demos made under the earlier scene draw (the variation in the rng) are neither extended nor replayed.
    write_index(tmp_path, "train", 0, log=lambda m: None)
    with pytest.raises(ValueError, match="scene draw 1 .*cannot be extended"):
        generate(["open_drawer"], 3, "train", tmp_path, 0, 1, SIZE, VIEWS, ["front"], 10, log=lambda m: None)
    with pytest.raises(ValueError, match="scene draw 1 .*cannot be replayed"):
        check_scene_draw(tmp_path, "train")
    with pytest.raises(ValueError, match="train split"):
        generate(["open_drawer"], 3, "test", tmp_path, 0, 1, SIZE, VIEWS, ["front"], 10, log=lambda m: None, scene_group=3)
