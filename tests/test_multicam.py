"""Several input cameras (the PerAct baseline's front + shoulders + wrist): Newton demos recorded with them, every camera fused
into the voxel grid (the Gaussian regressor keeps the front pixels), a short training run, closed-loop evaluation, clear errors."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
import torch

from mgwarp.config import load_experiment
from mgwarp.data.store import find_episodes
from mgwarp.data.dataset import DemoDataset, collate
from mgwarp.rig import camera_order
from mgwarp.data.fixture import write_fixture_demos
from mgwarp.runs import create_run_dir
from tiny import TINY_MODEL

CAMS = ["front", "left_shoulder", "wrist"]  # one fixed extra camera, one moving with the gripper
TINY = TINY_MODEL + [
    "data.image_size=16",
    "data.supervision_views=2",
    "data.train_episodes=1",
    "train.workers=0",
    "train.batch_size=2",
    "train.steps=2",
    "train.checkpoint_every=1",
    "tasks=[open_drawer]",
    "eval.episodes=1",
    "eval.max_steps=2",
    "eval.workers=1",
]


def exp_for(root, *extra):
    return load_experiment("quick", TINY + [f"data.root={root / 'data'}", f"run_root={root / 'runs'}", *extra])


@pytest.fixture(scope="module")
def newton(tmp_path_factory):
    """One open_drawer train episode recorded in Newton with the front, left_shoulder and wrist cameras (16 px)."""
    from mgwarp.tasks.demos.record import ensure_demos

    root = tmp_path_factory.mktemp("multicam")
    exp = exp_for(root, f"data.input_cameras=[{','.join(CAMS)}]")
    ensure_demos(exp, "train", log=lambda *_: None)
    return root, exp


def test_camera_order_front_first():
    assert camera_order(["wrist", "front", "left_shoulder", "wrist"]) == ["front", "wrist", "left_shoulder"]
    assert camera_order(["front"]) == ["front"]


def test_dataset_items_carry_every_camera(newton):
    root, exp = newton
    files = find_episodes(exp.data.root, "train", ["open_drawer"], 1)
    with h5py.File(files["open_drawer"][0], "r") as f:
        assert sorted(f["cameras"]) == sorted(CAMS)
        wrist_vm = f["cameras/wrist/viewmat"][()]
        left_vm = f["cameras/left_shoulder/viewmat"][()]
    assert wrist_vm.ndim == 3 and left_vm.shape == (4, 4)
    ds = DemoDataset(files, exp.data.sample_every, exp.eval.max_steps, 16, CAMS)
    front_only = DemoDataset(files, exp.data.sample_every, exp.eval.max_steps, 16)
    obs = {s.obs for s in ds.samples}
    assert len(obs) > 1
    seen = []
    for i, s in enumerate(ds.samples):
        it, it1 = ds[(i, 0, 1)], front_only[(i, 0, 1)]
        for cam in CAMS:
            assert it[f"{cam}_rgb"].shape == (16, 16, 3) and it[f"{cam}_depth"].shape == (16, 16)
            assert it[f"{cam}_K"].shape == (3, 3)
        np.testing.assert_array_equal(it["wrist_viewmat"], wrist_vm[s.obs].astype(np.float32))  # the observation frame's pose
        np.testing.assert_array_equal(it["left_shoulder_viewmat"], left_vm.astype(np.float32))
        assert not any(k.startswith(("wrist", "left_shoulder")) for k in it1)  # a front-only dataset's items stay as they were
        for k, v in it1.items():
            assert np.array_equal(np.asarray(v), np.asarray(it[k])) if not isinstance(v, str) else v == it[k]
        seen.append(it["wrist_viewmat"])
    assert not all(np.allclose(seen[0], v) for v in seen)  # the wrist camera moves with the gripper


def _occupied(voxels):
    return voxels[:, 9] > 0  # occupancy channel


def test_voxel_grid_fuses_every_camera(newton):
    from mgwarp.training.batch import FrozenEncoders, prepare_batch

    root, exp = newton
    one = exp_for(root, "data.input_cameras=[front]", "train.augment.enabled=false")
    multi = exp_for(root, f"data.input_cameras=[{','.join(CAMS)}]", "train.augment.enabled=false")
    files = find_episodes(exp.data.root, "train", ["open_drawer"], 1)
    ds = DemoDataset(files, exp.data.sample_every, exp.eval.max_steps, 16, CAMS)
    ds1 = DemoDataset(files, exp.data.sample_every, exp.eval.max_steps, 16)
    frozen = FrozenEncoders(one, "cpu")
    w = {"geo": 0.0, "sem": 0.0, "dyna": 0.0}
    items = [(0, 0, 0), (len(ds) - 1, 1, 1)]
    m_in, m_lab, _ = prepare_batch(collate([ds[i] for i in items]), multi, 0, frozen, "cpu", w)
    o_in, o_lab, _ = prepare_batch(collate([ds1[i] for i in items]), one, 0, frozen, "cpu", w)
    occ_m, occ_o = _occupied(m_in["voxels"]), _occupied(o_in["voxels"])
    for b in range(2):  # the same frame: every voxel the front camera fills is filled, and the other cameras add more
        assert bool((occ_m[b] | ~occ_o[b]).all())
        assert int(occ_m[b].sum()) > int(occ_o[b].sum()) > 0
    # the Gaussian regressor still gets one point per front pixel, the front camera's
    assert m_in["points"].shape == (2, 16 * 16, 3)
    assert torch.equal(m_in["points"], o_in["points"]) and torch.equal(m_in["valid"], o_in["valid"])
    for k in m_lab:
        assert torch.equal(m_lab[k], o_lab[k])
    # each extra camera on its own adds voxels too
    for cam in CAMS[1:]:
        two = exp_for(root, f"data.input_cameras=[front,{cam}]", "train.augment.enabled=false")
        t_in, _, _ = prepare_batch(collate([ds[i] for i in items]), two, 0, frozen, "cpu", w)
        assert int(_occupied(t_in["voxels"]).sum()) > int(occ_o.sum()), cam


def test_a_stored_frame_gives_the_training_inputs(newton):
    """mg render / mg view read an episode frame (read_episode), training a dataset item: the same voxels, points and proprio
    for a multi-camera run (mg render used to voxelize the front camera alone)."""
    from mgwarp.data.episode import read_episode
    from mgwarp.observation import episode_frames, episode_proprio, policy_inputs
    from mgwarp.training.batch import FrozenEncoders, prepare_batch

    root, exp = newton
    multi = exp_for(root, f"data.input_cameras=[{','.join(CAMS)}]", "train.augment.enabled=false")
    path = find_episodes(exp.data.root, "train", ["open_drawer"], 1)["open_drawer"][0]
    ds = DemoDataset({"open_drawer": [path]}, exp.data.sample_every, exp.eval.max_steps, 16, CAMS)
    frozen = FrozenEncoders(multi, "cpu")
    ep = read_episode(path)
    i = len(ds) - 1  # a later frame: the wrist camera has moved
    s = ds.samples[i]
    t_in, _, _ = prepare_batch(collate([ds[(i, 0, 0)]]), multi, 0, frozen, "cpu", {"geo": 0.0, "sem": 0.0, "dyna": 0.0})
    e_in = policy_inputs(
        episode_frames(ep, s.obs, CAMS),
        episode_proprio(ep, s.obs, s.step, exp.eval.max_steps)[None],
        frozen.language.encode([ep.instruction]),
        CAMS,
        exp.data.bounds,
        exp.model.voxel_size,
        "cpu",
    )
    front_only = policy_inputs(
        episode_frames(ep, s.obs, ["front"]),
        np.zeros((1, 4), np.float32),
        e_in["lang"],
        ["front"],
        exp.data.bounds,
        exp.model.voxel_size,
        "cpu",
    )
    for k in ("voxels", "points", "valid", "proprio", "lang"):
        assert torch.equal(e_in[k], t_in[k]), k
    assert int(_occupied(e_in["voxels"]).sum()) > int(_occupied(front_only["voxels"]).sum())


@pytest.fixture(scope="module")
def trained(newton):
    from mgwarp.training.trainer import Trainer

    root, exp = newton
    run = create_run_dir(exp, ["test"])
    assert Trainer(exp, run).run()["status"] == "finished"
    return run


def test_train_and_eval_with_several_cameras(trained, monkeypatch):
    from mgwarp.evaluation.evaluate import evaluate
    from mgwarp.evaluation.policy import Policy

    seen, order = [], []
    act = Policy.act

    def spy(self, frames, proprio, instruction):
        order.append(list(frames))
        seen.append(tuple(np.concatenate([np.asarray(frames[c][k]) for c in frames]) for k in ("rgb", "depth", "viewmat")))
        return act(self, frames, proprio, instruction)

    monkeypatch.setattr(Policy, "act", spy)
    summary, out = evaluate(trained)  # builds the missing Newton test split (with the run's cameras) first
    for name in ("episodes.jsonl", "summary.json", "success.md", "success.csv"):
        assert (out / name).is_file()
    assert summary["checkpoint_step"] == 2 and "| Average |" in (out / "success.md").read_text()
    assert order and all(o == CAMS for o in order)  # front first, then the others in data.input_cameras order
    assert seen and all(r.shape == (3, 16, 16, 3) and d.shape == (3, 16, 16) and v.shape == (3, 4, 4) for r, d, v in seen)
    r, d, v = seen[0]
    assert all((d[c] > 0).any() for c in range(3))  # every camera sees something
    assert not np.allclose(v[0], v[1]) and not np.allclose(v[1], v[2])
    # at reset the cameras match what the recorded test episode saw at its first frame (the same variation and seed)
    test_file = find_episodes(trained.parent.parent.parent / "data", "test", ["open_drawer"], 1)["open_drawer"][0]
    with h5py.File(test_file, "r") as f:
        for c, cam in enumerate(CAMS):
            vm = f[f"cameras/{cam}/viewmat"][()]
            np.testing.assert_allclose(v[c], vm[0] if vm.ndim == 3 else vm, atol=1e-4)

    pol = Policy(trained, "last")
    with pytest.raises(ValueError, match=r"frames: expected the input cameras .* missing \['left_shoulder', 'wrist'\]"):
        pol.act(
            {"front": {"rgb": r[:1], "depth": d[:1], "K": np.eye(3)[None], "viewmat": v[:1]}},
            np.zeros(4, np.float32),
            "open the drawer",
        )


def test_missing_camera_is_a_clear_error(newton, tmp_path):
    from mgwarp.training.trainer import Trainer

    root, _ = newton
    exp = exp_for(root, "data.input_cameras=[front,right_shoulder]")  # the Newton demos have no right_shoulder camera
    with pytest.raises(ValueError) as e:
        Trainer(exp, tmp_path / "run")
    msg = str(e.value)
    assert "'right_shoulder'" in msg and "episode_0000.h5" in msg and "regenerate" in msg and "mg generate-demos" in msg
    write_fixture_demos(tmp_path / "fx", ["open_drawer"], episodes=1, image_size=16, views=2)  # front camera only
    with pytest.raises(ValueError, match="'wrist' camera"):
        DemoDataset(find_episodes(tmp_path / "fx", "train", ["open_drawer"], 1), 10, 25, 16, ["front", "wrist"])
